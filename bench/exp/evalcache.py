"""`usg eval` on the held-out test seeds (from seed 0), with its JSON summary cached in a
file, for the trial scripts (crossplay.py, snapshots.py)."""
import json
import os
import subprocess


def play(usg, scenario, episodes, uav, ugv, cache, newer_than=None):
    """The summary of `usg eval --uav UAV --ugv UGV`, read from `cache` where it exists (and,
    with `newer_than`, a file or a list of files, is no older than any of them), else played
    and written there."""
    if isinstance(newer_than, str):
        newer_than = [newer_than]
    if os.path.exists(cache) and all(
            os.path.getmtime(cache) >= os.path.getmtime(f) for f in newer_than or []):
        return json.load(open(cache))
    out = subprocess.run(
        [usg, "eval", "--uav", uav, "--ugv", ugv, "--scenario", scenario,
         "--episodes", str(episodes), "--seed", "0", "--json"],
        check=True, capture_output=True, text=True).stdout
    e = json.loads(out)  # refuse to cache anything but a summary
    open(cache, "w").write(out)
    return e


def pct(e):
    """A win rate with its 95% interval, as the results tables print it."""
    return f"{100 * e['win_rate']:.1f}% [{100 * e['win_ci'][0]:.1f}–{100 * e['win_ci'][1]:.1f}]"
