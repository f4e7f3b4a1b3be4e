"""Cross-play of trained runs: every run's final UAVs against every run's final UGVs (and
the scripted evader), on the held-out test seeds 0…999, as a markdown table with 95%
intervals. Results are cached in each UAV run's folder (crossplay-<ugv run>.json), so a
rerun only plays what is new; a run trained further since is played again.

`--uavs-only RUN_DIR...` adds rows for runs whose UAVs are played against the same UGVs but
whose own UGVs are not a column (runs trained against the fixed scripted evader, whose
UGVs never learned).

Usage: python3 bench/exp/crossplay.py SCENARIO RUN_DIR... [--uavs-only RUN_DIR...] [--usg PATH] [--episodes N]
"""
import argparse
import os

from evalcache import pct, play as eval_cached

ap = argparse.ArgumentParser()
ap.add_argument("scenario")
ap.add_argument("runs", nargs="+")
ap.add_argument("--usg", default=os.environ.get("USG", "target/release/usg"))
ap.add_argument("--episodes", type=int, default=1000)
ap.add_argument("--uavs-only", nargs="*", default=[])
a = ap.parse_args()


def play(uav, ugv):
    tag = "scripted" if ugv == "scripted" else os.path.basename(ugv.rstrip("/"))
    cache = os.path.join(uav, f"crossplay-{tag}-{a.episodes}.json")
    # A cached result counts only while it is newer than both runs' final checkpoints.
    ckpts = [os.path.join(d, "checkpoint.usgc") for d in (uav, ugv) if d != "scripted"]
    return eval_cached(a.usg, a.scenario, a.episodes, uav, ugv, cache, newer_than=ckpts)


name = lambda r: os.path.basename(r.rstrip("/"))


def row(uav, label):
    """Prints the row of `uav`'s UAVs (against the scripted evader, then each run's UGVs);
    returns the (UGV run, win rate) pairs."""
    cells, wins = [pct(play(uav, "scripted"))], []
    for u in a.runs:
        e = play(uav, u)
        cells.append(pct(e))
        wins.append((u, e["win_rate"]))
    print(f"| {label} | " + " | ".join(cells) + " |")
    return wins


print("| UAVs of ↓ against UGVs of → | scripted | " + " | ".join(map(name, a.runs)) + " |")
print("|---" * (len(a.runs) + 2) + "|")
diag, off = [], []
for r in a.runs:
    for u, w in row(r, name(r)):
        (diag if u == r else off).append(w)
extra = [w for r in a.uavs_only for _, w in row(r, f"{name(r)} (UAVs only)")]
print()
mean = lambda v: 100 * sum(v) / len(v) if v else float("nan")
print(f"Mean win rate against their own UGVs {mean(diag):.1f}%, against the other runs' UGVs {mean(off):.1f}%.")
if extra:
    print(f"Mean win rate of the --uavs-only runs against these UGVs {mean(extra):.1f}%.")
