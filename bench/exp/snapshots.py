"""A run's course on the held-out test seeds: every checkpoint copy in RUN/snapshots/
(`snapshot_every`) and the final checkpoint, against the scripted evader and against the
UGVs of the same checkpoint, 1,000 episodes each from seed 0. Results are cached beside each
snapshot (NAME-scripted.json, NAME-self.json), so a rerun only plays what is new.

Usage: python3 bench/exp/snapshots.py SCENARIO RUN_DIR [--usg PATH] [--episodes N] [--final]
  --final: also the run's latest checkpoint.usgc (cached as RUN/snapshots/final-*.json,
  invalidated when the checkpoint is newer).
"""
import argparse
import glob
import os

from evalcache import pct, play as eval_cached

ap = argparse.ArgumentParser()
ap.add_argument("scenario")
ap.add_argument("run")
ap.add_argument("--usg", default=os.environ.get("USG", "target/release/usg"))
ap.add_argument("--episodes", type=int, default=1000)
ap.add_argument("--final", action="store_true")
a = ap.parse_args()


def play(ckpt, ugv, cache):
    return eval_cached(a.usg, a.scenario, a.episodes, ckpt, ugv, cache, newer_than=ckpt)


snaps = sorted(glob.glob(os.path.join(a.run, "snapshots", "ckpt-*.usgc")))
rows = [(int(os.path.basename(p)[5:-5]), p, p[:-5]) for p in snaps]
if a.final:
    ck = os.path.join(a.run, "checkpoint.usgc")
    rows.append((None, ck, os.path.join(a.run, "snapshots", "final")))
print("| UAV updates | against the scripted evader | against the same checkpoint's UGVs | 1st / 2nd / 3rd lock against the scripted evader, s (episodes) |")
print("|---|---|---|---|")
lock = lambda e: " / ".join("–" if t is None else f"{t:.1f} ({c})" for t, c in zip(e["lock_times"], e["lock_counts"]))
for upd, ckpt, stem in rows:
    s = play(ckpt, "scripted", stem + "-scripted.json")
    o = play(ckpt, ckpt, stem + "-self.json")
    if upd is None:  # the updates are in the policy's description: "… (N updates)"
        upd = int(s["uav_policy"].rsplit("(", 1)[1].split()[0])
        label = f"{upd:,} (final checkpoint)"
    else:
        label = f"{upd:,}"
    print(f"| {label} | {pct(s)} | {pct(o)} | {lock(s)} |")
