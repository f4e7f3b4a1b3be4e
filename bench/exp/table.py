"""The trials table of docs/results.md, from runs/exp/trials.jsonl (one line per trial).

Usage: python3 bench/exp/table.py [runs/exp/trials.jsonl] [--locks]
  --locks: a second table of the 1st / 2nd / 3rd simultaneous-lock times (s, mean over
  the episodes that reached them) and counts, final policies against the scripted evader.
"""
import json
import sys

args = [a for a in sys.argv[1:] if not a.startswith("--")]
path = args[0] if args else "runs/exp/trials.jsonl"
trials = [json.loads(l) for l in open(path) if l.strip()]
pct = lambda w: f"{100 * w['win']:.1f}% [{100 * w['ci'][0]:.1f}–{100 * w['ci'][1]:.1f}]"


def mix(t):
    s, p = t.get("scripted_ugvs", 0), t.get("past_ugvs", 0)
    if s == 1:
        return "scripted (fixed)"
    u = t.get("past_uavs", 0)
    extra = f", {100 * u:.0f}% past UAVs" if u else ""
    return f"learning ({100 * s:.0f}% scripted, {100 * p:.0f}% past{extra})"


def settings(t):
    c = t.get("config") or "default.toml"
    return c.rsplit("/", 1)[-1].removesuffix(".toml")


if "--locks" in sys.argv:
    print("| trial | 1st lock (s) | 2nd | 3rd | episodes with 1 / 2 / 3 locks (of 1000) |")
    print("|---|---|---|---|---|")
    for t in trials:
        f = t["final-scripted"]
        lt, lc = f["lock_times"], f["lock_counts"]
        print(f"| {t['name']} | " + " | ".join("–" if x is None else f"{x:.1f}" for x in lt) + f" | {' / '.join(map(str, lc))} |")
    sys.exit()

print("| trial | algo | scenario | settings | seed | opponent | episodes | UAV updates | train (s) | final vs scripted | best.usgc vs scripted | final vs own final UGVs | final: team reward (detect / lock / events) | saturated / critic Q vs MC return (last validation) |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for t in trials:
    f = t["final-scripted"]
    terms = f["terms"]
    dg = t.get("diagnostics", {})
    sat = f"{dg['uav/saturated_fraction']:.2f}" if "uav/saturated_fraction" in dg else "–"
    if "eval/q_bias" in dg:
        sat += f" / {dg['eval/q_pred']:.1f} vs {dg['eval/q_mc']:.1f}"
    own = pct(t["final-self"]) if t.get("scripted_ugvs", 0) < 1 else "(untrained UGVs)"
    print(
        f"| {t['name']} | {t['algo']} | {t['scenario']} | {settings(t)} | {t['seed']} | {mix(t)} | {t['episodes']} | {t['uav_updates']} | {t['train_s']} "
        f"| {pct(f)} | {pct(t['best-scripted'])} | {own} "
        f"| {f['team_reward']:.1f} ({terms['team_detect']:.1f} / {terms['team_lock']:.1f} / {terms['team_lock_event']:.1f}) | {sat} |"
    )
