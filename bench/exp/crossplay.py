"""Cross-play of trained runs: every run's final UAVs against every run's final UGVs (and
the scripted evader), on the held-out test seeds 0…999, as a markdown table with 95%
intervals. Results are cached in each UAV run's folder (crossplay-<ugv run>.json), so a
rerun only plays what is new; a run trained further since is played again.

`--uavs-only RUN_DIR...` adds rows for runs whose UAVs are played against the same UGVs but
whose own UGVs are not a column (runs trained against the fixed scripted evader, whose
UGVs never learned).

`--by-arm`: instead of one row and column per run, one per arm (the run name's first
dash-separated part, `PDL` of `PDL-s1-pdrm-0`): each cell the mean win rate over the arm's
runs against the other arm's runs' UGVs, a run's own UGVs left out (they are the diagonal
cells' own column, `own UGVs`); and each arm's mean against every learned UGV set but its
own.

Usage: python3 bench/exp/crossplay.py SCENARIO RUN_DIR... [--uavs-only RUN_DIR...] [--usg PATH] [--episodes N] [--by-arm]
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
ap.add_argument("--by-arm", action="store_true")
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


mean = lambda v: 100 * sum(v) / len(v) if v else float("nan")
cell = lambda v: f"{mean(v):.1f}%" if v else "–"


def by_arm():
    """The arm-by-arm table of `--by-arm`."""
    arm = lambda r: name(r).split("-")[0]
    ugv_arms = list(dict.fromkeys(arm(r) for r in a.runs))
    uav_runs = [(r, False) for r in a.runs] + [(r, True) for r in a.uavs_only]
    uav_arms = list(dict.fromkeys((arm(r), only) for r, only in uav_runs))
    print("| UAVs of ↓ against UGVs of → | runs | scripted | own UGVs | "
          + " | ".join(ugv_arms) + " | all learned UGVs but their own |")
    print("|---" * (len(ugv_arms) + 5) + "|")
    for ua, only in uav_arms:
        runs = [r for r, o in uav_runs if arm(r) == ua and o == only]
        scripted = [play(r, "scripted")["win_rate"] for r in runs]
        own = [play(r, r)["win_rate"] for r in runs if not only]
        cells, others = [], []
        for ga in ugv_arms:
            v = [play(r, u)["win_rate"] for r in runs for u in a.runs if arm(u) == ga and u != r]
            others += v
            cells.append(cell(v))
        label = f"{ua} (UAVs only)" if only else ua
        print(f"| {label} | {len(runs)} | {cell(scripted)} | {cell(own)} | "
              + " | ".join(cells) + f" | {cell(others)} |")
    print()
    print(f"Each cell is a mean over runs and UGV sets of {a.episodes} test episodes each (seeds 0…{a.episodes - 1}).")


if a.by_arm:
    by_arm()
    raise SystemExit(0)

print("| UAVs of ↓ against UGVs of → | scripted | " + " | ".join(map(name, a.runs)) + " |")
print("|---" * (len(a.runs) + 2) + "|")
diag, off = [], []
for r in a.runs:
    for u, w in row(r, name(r)):
        (diag if u == r else off).append(w)
extra = [w for r in a.uavs_only for _, w in row(r, f"{name(r)} (UAVs only)")]
print()
print(f"Mean win rate against their own UGVs {mean(diag):.1f}%, against the other runs' UGVs {mean(off):.1f}%.")
if extra:
    print(f"Mean win rate of the --uavs-only runs against these UGVs {mean(extra):.1f}%.")
