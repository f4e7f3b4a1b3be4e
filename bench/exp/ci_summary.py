#!/usr/bin/env python3
"""The commander's traffic over a CI run's training, from its episodes.csv.

Usage: bench/exp/ci_summary.py RUN_DIR [WINDOW]

Per window of WINDOW episodes (default 50), then over the whole run: requests per
episode, the share answered and applied, the share left unanswered, the mean latency from
report to the answer applying (simulated seconds), and the position error of the beliefs
an answer replaced, before and after, over the beliefs the group had (metres), with the
number of UGVs the group knew nothing of until an answer told it.

Columns missing from an older log print as '-'.
"""
import csv
import sys


def num(row, key):
    v = row.get(key, "")
    try:
        return float(v)
    except ValueError:
        return None


def summarise(rows):
    req = sum(num(r, "ci_requests") or 0 for r in rows)
    app = sum(num(r, "ci_applied") or 0 for r in rows)
    una = sum(num(r, "ci_unanswered") or 0 for r in rows)
    told = sum(num(r, "ci_told") or 0 for r in rows)
    # Per-episode means weighted back into sums.
    lat = sum((num(r, "ci_latency_s") or 0) * (num(r, "ci_applied") or 0) for r in rows)
    before = after_known = known = 0.0
    has_known_col = any(r.get("ci_error_after_known_m", "") != "" for r in rows)
    for r in rows:
        b, a = num(r, "ci_error_before_m"), num(r, "ci_error_after_known_m")
        if b is None:
            continue
        # ci_error_before_m is a mean over the beliefs the group had; their count is
        # not in the log, so episodes weigh equally.
        before += b
        after_known += a if a is not None else 0
        known += 1
    n = len(rows)
    fmt = lambda x, f="%.1f": "-" if x is None else f % x
    return [
        str(n),
        fmt(req / n if n else None, "%.2f"),
        fmt(100 * app / req if req else None),
        fmt(100 * una / req if req else None),
        fmt(lat / app if app else None, "%.2f"),
        fmt(told / n if n else None, "%.2f"),
        fmt(before / known if known else None),
        fmt(after_known / known if known and has_known_col else None),
        fmt(sum(num(r, "win") or 0 for r in rows) / n * 100 if n else None),
    ]


def main():
    d = sys.argv[1]
    w = int(sys.argv[2]) if len(sys.argv) > 2 else 50
    rows = list(csv.DictReader(open(f"{d}/episodes.csv")))
    head = ["episodes", "n", "requests/ep", "applied %", "unanswered %", "latency s",
            "beliefs told/ep", "error before m", "error after m", "train win %"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for k in range(0, len(rows), w):
        part = rows[k:k + w]
        print(f"| {k + 1}–{k + len(part)} | " + " | ".join(summarise(part)) + " |")
    print("| **all** | " + " | ".join(summarise(rows)) + " |")


if __name__ == "__main__":
    main()
