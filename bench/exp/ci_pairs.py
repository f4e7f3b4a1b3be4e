#!/usr/bin/env python3
"""The CI comparison of docs/results.md from runs/exp: per source run (PDRM-MADDPG), the
200-episode continuations with CI and without, their held-out figures (test seeds 0-999,
from runs/exp/trials.jsonl) and their validation courses (validation.csv).

Usage: bench/exp/ci_pairs.py SCENARIO SEED... [--prefix S9 --ci CIr --pd PDr]
       [--arms PDr:pdrm,CIx:pdrm,AS:acs,FAs:fale,FCs:fci]
(`--arms`: every continuation of the source, PREFIX:TAG for runs/exp/PREFIX-sSCENARIO-TAG-SEED;
by default the --pd and --ci pair. `--self`: arms trained against learning UGVs, with the
final checkpoint against its own final UGVs beside the scripted evader, and validation
against both. `--source-tag maddpg`: the sources are runs/exp/PREFIX-sSCENARIO-maddpg-SEED.)
"""
import argparse
import csv
import json


# The algorithms whose actors ask as μ_CI says (tested with the oracle in the loop too).
CI_ALGOS = ("pdrm-maddpg-ci", "acs-acl", "fre-ale")


def trials():
    out = {}
    for line in open("runs/exp/trials.jsonl"):
        t = json.loads(line)
        out[t["name"]] = t  # the last line of a name wins (a rerun of its tests)
    return out


def win(t, key):
    if t is None or key not in t:
        return "–"
    e = t[key]
    return f"{100 * e['win']:.1f}% [{100 * e['ci'][0]:.1f}–{100 * e['ci'][1]:.1f}]"


def locks(t):
    if t is None:
        return "–"
    lt = t["final-scripted"]["lock_times"]
    return " / ".join("–" if x is None else f"{x:.1f}" for x in lt)


def course(name, column="win_scripted"):
    try:
        rows = list(csv.DictReader(open(f"runs/exp/{name}/validation.csv")))
    except (FileNotFoundError, ValueError):
        return "–"
    return ", ".join(f"{100 * float(r[column]):.0f}" if r.get(column) else "–" for r in rows)


def test_win(name, file):
    """A test's win rate and interval from runs/exp/NAME/FILE, and the test itself (None
    where there is none)."""
    try:
        j = json.load(open(f"runs/exp/{name}/{file}"))
    except (FileNotFoundError, ValueError):
        return "–", None
    lo, hi = j["win_ci"]
    return f"{100 * j['win_rate']:.1f}% [{100 * lo:.1f}–{100 * hi:.1f}]", j


def ci_test(name):
    w, j = test_win(name, "test-final-scripted-ci.json")
    return w if j is None else f"{w} ({j['interaction']['requests_per_episode']:.1f} requests an episode)"


def oracle5(name):
    """The final checkpoint with the oracle asked every 5 s at test, whatever its training
    (`test-final-scripted-oracle5.json`: usg eval ... --commander oracle --ask-every 5)."""
    return test_win(name, "test-final-scripted-oracle5.json")[0]


def dropped(name):
    try:
        j = json.load(open(f"runs/exp/{name}/train.json"))
    except (FileNotFoundError, ValueError):
        return "–"
    total = j["uav_steps"] + j["dropped_steps"]
    return f"{100 * j['dropped_steps'] / max(total, 1):.1f}%"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario")
    ap.add_argument("seeds", nargs="+")
    ap.add_argument("--prefix", default="S9")
    ap.add_argument("--ci", default="CIr")
    ap.add_argument("--pd", default="PDr")
    ap.add_argument("--arms", default=None)
    ap.add_argument("--self", action="store_true", dest="own")
    ap.add_argument("--source-tag", default="pdrm")
    a = ap.parse_args()
    arms = [tuple(x.split(":")) for x in (a.arms or f"{a.pd}:pdrm,{a.ci}:pdrm").split(",")]
    t = trials()
    head = ["seed", "run", "algo", "UAV updates", "train (s)", "steps dropped", "final vs scripted", "best.usgc",
            "with the oracle at test (μ_CI asks)", "with the oracle every 5 s at test", "1st / 2nd / 3rd lock (s)",
            "validation every 10,000 updates (%)"]
    if a.own:
        head += ["final vs own final UGVs", "validation vs the current UGVs (%)"]
    print("| " + " | ".join(head) + " |")
    print("|---" * len(head) + "|")
    for s in a.seeds:
        for p, tag in [(a.prefix, a.source_tag)] + arms:
            name = f"{p}-s{a.scenario}-{tag}-{s}"
            r = t.get(name)
            algo = r["algo"] if r else "–"
            upd = f"{r['uav_updates']:,}" if r else "–"
            secs = str(r["train_s"]) if r else "–"
            print(f"| {s} | {name} | {algo} | {upd} | {secs} | {dropped(name)} | {win(r, 'final-scripted')} | {win(r, 'best-scripted')} | {ci_test(name) if algo in CI_ALGOS else '–'} | {oracle5(name)} | {locks(r)} | {course(name)} |" + (f" {win(r, 'final-self')} | {course(name, 'win_self')} |" if a.own else ""))


if __name__ == "__main__":
    main()
