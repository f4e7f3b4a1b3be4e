"""The trials table of docs/results.md, from runs/exp/trials.jsonl (one line per trial).

Usage: python3 bench/exp/table.py [runs/exp/trials.jsonl]
"""
import json
import sys

path = sys.argv[1] if len(sys.argv) > 1 else "runs/exp/trials.jsonl"
pct = lambda w: f"{100 * w['win']:.1f}% [{100 * w['ci'][0]:.1f}–{100 * w['ci'][1]:.1f}]"
print("| trial | scenario | seed | episodes | UAV updates | train (s) | final vs scripted | best.usgc vs scripted | final: team reward (detect / lock / events) | saturated / critic Q vs MC return (last validation) |")
print("|---|---|---|---|---|---|---|---|---|---|")
for line in open(path):
    t = json.loads(line)
    f = t["final-scripted"]
    terms = f["terms"]
    dg = t.get("diagnostics", {})
    sat = f"{dg['uav/saturated_fraction']:.2f}" if "uav/saturated_fraction" in dg else "–"
    if "eval/q_bias" in dg:
        sat += f" / {dg['eval/q_pred']:.1f} vs {dg['eval/q_mc']:.1f}"
    print(
        f"| {t['name']} | {t['scenario']} | {t['seed']} | {t['episodes']} | {t['uav_updates']} | {t['train_s']} "
        f"| {pct(f)} | {pct(t['best-scripted'])} "
        f"| {f['team_reward']:.1f} ({terms['team_detect']:.1f} / {terms['team_lock']:.1f} / {terms['team_lock_event']:.1f}) | {sat} |"
    )
