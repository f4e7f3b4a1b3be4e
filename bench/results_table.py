"""Prints the tables of docs/results.md from runs/results/*.json (written by bench/results.sh)."""
import json, os, statistics, sys

OUT = sys.argv[1] if len(sys.argv) > 1 else "runs/results"


def load(p):
    with open(p) as f:
        return json.load(f)


def pct(x):
    return f"{100 * x:.1f}%"


def ci(d):
    return f"{pct(d['win_rate'])} [{100 * d['win_ci'][0]:.1f}–{100 * d['win_ci'][1]:.1f}]"


def locks(d):
    return " / ".join("–" if t is None else f"{t:.1f}" for t in d["lock_times"])


rows = []
for s in ("1", "2"):
    for algo in ("pdrm-maddpg", "maddpg"):
        for seed in (0, 1, 2):
            d = f"{OUT}/s{s}-{algo}-{seed}"
            if not os.path.exists(d + ".eval-selected.json"):
                continue
            sc, tr, se = (load(d + x) for x in (".eval-scripted.json", ".eval-trained.json", ".eval-selected.json"))
            train = load(d + ".train.json")
            secs = open(d + "/train_seconds").read().strip()
            sel = os.path.basename(open(d + "/selected").read().strip())
            rows.append((s, algo, seed, sc, tr, se, train, secs, sel))

print("| scen | UAV algo | seed | train (s) | updates | final vs scripted | final vs its trained UGVs | selected snapshot | selected vs scripted | lock 1st/2nd/3rd (s), selected vs scripted |")
print("|---|---|---|---|---|---|---|---|---|---|")
for s, algo, seed, sc, tr, se, train, secs, sel in rows:
    print(f"| {s} | {algo} | {seed} | {secs} | {train['uav_updates']} | {ci(sc)} | {ci(tr)} | {sel} | {ci(se)} | {locks(se)} |")
print()
print("| scen | UAV algo | final vs scripted, mean ± sd over seeds | final vs trained UGVs | selected vs scripted |")
print("|---|---|---|---|---|")
for s in ("1", "2"):
    for algo in ("pdrm-maddpg", "maddpg"):
        g = [r for r in rows if r[0] == s and r[1] == algo]
        if not g:
            continue
        def ms(k):
            v = [100 * r[k]["win_rate"] for r in g]
            return f"{statistics.mean(v):.1f} ± {statistics.pstdev(v):.1f}% (n={len(v)})"
        print(f"| {s} | {algo} | {ms(3)} | {ms(4)} | {ms(5)} |")
