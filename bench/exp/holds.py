"""Whether a run's training reward holds (issue 7's criterion: the smoothed team-reward
curve never falls more than 20% below its peak in the second half of training): the team
reward of episodes.csv, smoothed over a trailing window of episodes, and the deepest fall
below its running peak (the highest value so far) in the second half of the run. Per opponent as well, since a run's episodes mix
the scripted evader (0), past UGV snapshots (1), the current UGVs (2) and past UAVs (3,
whose team reward is the frozen UAVs').

With --validation it reads validation.csv instead: the team reward of the deterministic
policy on the 100 validation seeds against the scripted evader, one point every
`validate_every` UAV updates, smoothed over W points. The opponent is the same at every
point, so a fall there is the UAVs' own, not a stronger opponent's.

Usage: python3 bench/exp/holds.py RUN_DIR... [--window W] (default 100 episodes)
       python3 bench/exp/holds.py RUN_DIR... --validation [--window W] (default 5 points)
"""
import argparse
import csv

ap = argparse.ArgumentParser()
ap.add_argument("runs", nargs="+")
ap.add_argument("--window", type=int)
ap.add_argument("--validation", action="store_true")
a = ap.parse_args()
if a.window is None:
    a.window = 5 if a.validation else 100


def smooth(v, w):
    out, s = [], 0.0
    for i, x in enumerate(v):
        s += x
        if i >= w:
            s -= v[i - w]
        out.append(s / min(i + 1, w))
    return out


def holds(v, w):
    """(running peak, value, value ÷ peak, index in v) at the deepest fall below the running
    peak in the second half, counting from the first full window."""
    if len(v) < 2 * w:
        return None
    sm = smooth(v, w)[w - 1:]
    worst = None
    peak = float("-inf")
    for i, x in enumerate(sm):
        peak = max(peak, x)
        if i >= len(sm) // 2 and peak > 0 and (worst is None or x / peak < worst[2]):
            worst = (peak, x, x / peak, i + w - 1)
    return worst


if a.validation:
    print(f"| run | validations | UAV updates at the deepest fall | running peak of the {a.window}-point mean team reward against the scripted evader (validation seeds) | at the deepest fall in the second half | ÷ peak | final |")
    print("|---|---|---|---|---|---|---|")
    for run in a.runs:
        rows = list(csv.DictReader(open(f"{run}/validation.csv")))
        v = [float(r["team_reward_scripted"]) for r in rows]
        h = holds(v, a.window)
        if h is None:
            continue
        peak, low, ratio, i = h
        at = int(rows[i]["uav_updates"])
        flag = "" if ratio >= 0.8 else " (falls > 20%)"
        print(f"| {run.rstrip('/').rsplit('/', 1)[-1]} | {len(v)} | {at:,} | {peak:.1f} | {low:.1f} | {ratio:.2f}{flag} | {smooth(v, a.window)[-1]:.1f} |")
    raise SystemExit

print(f"| run | episodes | opponent | running peak of the {a.window}-episode mean team reward | at the deepest fall in the second half | ÷ peak |")
print("|---|---|---|---|---|---|")
names = {None: "all", 0: "scripted", 1: "past UGVs", 2: "current UGVs"}
for run in a.runs:
    rows = list(csv.DictReader(open(f"{run}/episodes.csv")))
    for opp in [None, 0, 1, 2]:
        v = [float(r["episode_reward"]) for r in rows
             if opp is None or (r["opponent"] and int(float(r["opponent"])) == opp)]
        h = holds(v, a.window)
        if h is None:
            continue
        peak, low, ratio, _ = h
        flag = "" if ratio >= 0.8 else " (falls > 20%)"
        print(f"| {run.rstrip('/').rsplit('/', 1)[-1]} | {len(v)} | {names[opp]} | {peak:.1f} | {low:.1f} | {ratio:.2f}{flag} |")
