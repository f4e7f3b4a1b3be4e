#!/usr/bin/env python3
"""The fault table of docs/operations.md, from real processes on loopback.

A `usg learner`, two `usg actor`s (asking an oracle `usg commander` every 5 s) and a
`usg monitor --json` on one machine; then, one after the other: kill -9 of an actor and its
restart, kill -9 of the learner and its restart on the same folder, kill -9 of the
commander and its restart, SIGSTOP of an actor for STOP_S seconds, and FLOOD actors at once.
Each fault prints what was lost and how long recovery took, as seen on the bus by the
monitor (and the learner's counters), and one JSON line per fault at the end.

Then, with every role a client of a `usg router` (a fresh run): kill -9 of the router and
its restart on the same endpoint.

--secure runs it all on a closed bus (`usg certs`, every role `--secure`, TLS endpoints).
--only-router skips the peer-to-peer faults, --only-flood runs the flood alone.

Usage: bench/exp/faults.py [USG] [--stop-s 60] [--flood 16] [--out DIR] [--secure] [--only-router | --only-flood]
"""
import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import threading
import time

SCENARIO = 'name = "faults"\n[episode]\nsteps = 300\n'
CONFIG = "checkpoint_every = 200\neval_every = 0\nreplay_capacity = 200000\n"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Watch:
    """The monitor's JSON lines, as they come: the latest snapshot and a waiter."""

    def __init__(self, usg, bus, log, run="faults"):
        self.p = subprocess.Popen(
            [usg, "monitor", "--run", run, *bus, "--json", "--interval", "0.25"],
            stdout=subprocess.PIPE, stderr=log, text=True)
        self.last = {}
        self.lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            try:
                s = json.loads(line)
            except ValueError:
                continue
            with self.lock:
                self.last = s

    def now(self):
        with self.lock:
            return self.last

    def wait(self, what, pred, limit=300):
        t0 = time.time()
        while time.time() - t0 < limit:
            s = self.now()
            try:
                if s and pred(s):
                    return time.time() - t0, s
            except (KeyError, TypeError, IndexError):
                pass
            time.sleep(0.05)
        raise SystemExit(f"timed out after {limit} s waiting for {what}; last: {json.dumps(self.now())[:2000]}")


def learner_value(s, k):
    return s.get("learner", {}).get(k, 0.0)


def actor(s, i):
    for a in s.get("actors", []):
        if a["id"] == i:
            return a
    return {}


def alive(s, role):
    return s.get("alive", {}).get(role, [])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("usg", nargs="?", default="target/release/usg")
    ap.add_argument("--stop-s", type=float, default=60)
    ap.add_argument("--flood", type=int, default=16)
    ap.add_argument("--out", default="runs/faults")
    ap.add_argument("--secure", action="store_true")
    ap.add_argument("--only-router", action="store_true")
    ap.add_argument("--only-flood", action="store_true")
    a = ap.parse_args()
    shutil.rmtree(a.out, ignore_errors=True)
    os.makedirs(a.out)
    open(f"{a.out}/faults.toml", "w").write(SCENARIO)
    open(f"{a.out}/learner.toml", "w").write(CONFIG)
    log = open(f"{a.out}/roles.log", "w")
    proto = "tcp"
    sec = []
    if a.secure:
        subprocess.run([a.usg, "certs", f"{a.out}/certs", "--actors", str(a.flood + 12)], check=True,
                       stdout=subprocess.DEVNULL, stderr=log)
        proto, sec = "tls", ["--secure", f"{a.out}/certs"]
    rows = []
    if not a.only_router:
        rows += peer_faults(a, log, proto, sec)
    if not a.only_flood:
        rows += router_fault(a, log, proto, sec)
    for r in rows:
        print(json.dumps(r))
    json.dump(rows, open(f"{a.out}/faults{'-secure' if a.secure else ''}.json", "w"), indent=1)


def roles(a, log, run, sec, learner_bus, bus):
    """Starters of the learner, an actor and the commander of `run`."""
    common = ["--run", run, "--scenario", f"{a.out}/faults.toml", *sec]

    def learner():
        return subprocess.Popen([a.usg, "learner", "--algo", "pdrm-maddpg", *common, "--config", f"{a.out}/learner.toml",
                                 "--out", f"{a.out}/{run}", *learner_bus], stdout=log, stderr=log)

    def actor_p(i):
        return subprocess.Popen([a.usg, "actor", "--id", str(i), *common, *bus, "--envs", "2",
                                 "--ask-every", "5", "--oracle-truth"], stdout=log, stderr=log)

    def commander():
        return subprocess.Popen([a.usg, "commander", "--run", run, *sec, *bus,
                                 "--log", f"{a.out}/{run}-interactions.jsonl"], stdout=log, stderr=log)
    return learner, actor_p, commander


def router_fault(a, log, proto, sec):
    """kill -9 of the router every role reaches as a client, and its restart."""
    port = free_port()
    ep = f"{proto}/127.0.0.1:{port}"
    bus = ["--mode", "client", "--connect", ep]

    def router():
        return subprocess.Popen([a.usg, "router", "--listen", ep, *sec], stdout=log, stderr=log)
    learner, actor_p, commander = roles(a, log, "faults-r", sec, bus, bus)
    R = router()
    time.sleep(0.5)
    L = learner()
    actors = {i: actor_p(i) for i in (0, 1)}
    C = commander()
    W = Watch(a.usg, [*bus, *sec], log, run="faults-r")
    t, s = W.wait("the learner training with both actors through the router",
                  lambda s: learner_value(s, "uav_updates") > 300 and len(alive(s, "actor")) == 2, 600)
    print(f"router: warm after {t:.1f} s: {learner_value(s, 'uav_updates'):.0f} updates")
    s = W.now()
    u0, lost0, drop0 = (learner_value(s, k) for k in ("uav_updates", "bus_lost_batches", "bus_dropped_steps"))
    b0 = {i: actor(s, i).get("batches", 0) for i in (0, 1)}
    R.kill()
    R.wait()
    t_kill = time.time()
    time.sleep(5)
    R = router()
    t_up = time.time()  # the waits below count from here
    # Everyone reconnects: the monitor hears the learner and both actors' batches again.
    t_back, s = W.wait("both actors' batches through the new router",
                       lambda s: all(actor(s, i).get("batches", 0) > b0[i] for i in (0, 1))
                       and len(alive(s, "actor")) == 2 and alive(s, "learner") == [0], 300)
    t_train, s = W.wait("the learner updating again", lambda s: learner_value(s, "uav_updates") > u0 + 50, 300)
    time.sleep(3)
    s = W.now()
    row = dict(fault=f"kill -9 of the router (all roles clients{', closed bus' if sec else ''}), restarted after 5 s",
               reconnected_s_after_restart=round(t_back, 2),
               training_again_s_after_restart=round(t_back + t_train, 2),
               down_s=round(t_up - t_kill, 1),
               lost_batches=learner_value(s, "bus_lost_batches") - lost0,
               dropped_steps=learner_value(s, "bus_dropped_steps") - drop0,
               statuses={k: v.get("detail") for k, v in s.get("status", {}).items()})
    print(row)
    for p in [*actors.values(), C, L, W.p, R]:
        p.kill()
    return [row]


def peer_faults(a, log, proto, sec):
    port = free_port()
    ep = f"{proto}/127.0.0.1:{port}"
    learner, actor_p, commander = roles(a, log, "faults", sec, ["--listen", ep], ["--connect", ep])
    rows = []
    L = learner()
    actors = {i: actor_p(i) for i in (0, 1)}
    C = commander()
    W = Watch(a.usg, ["--connect", ep, *sec], log)
    t, s = W.wait("the learner training with both actors",
                  lambda s: learner_value(s, "uav_updates") > 300 and len(alive(s, "actor")) == 2, 600)
    print(f"warm after {t:.1f} s: {learner_value(s, 'uav_updates'):.0f} updates")

    if a.only_flood:
        return rows + flood_fault(a, W, L, actor_p) + stop(actors, C, L, W)

    # 1. kill -9 of an actor, then its restart.
    u0 = learner_value(W.now(), "uav_updates")
    actors[1].kill()
    t_gone, s = W.wait("the learner to see actor 1 gone", lambda s: 1 not in alive(s, "actor"))
    time.sleep(5)
    u1 = learner_value(W.now(), "uav_updates")
    b0 = actor(W.now(), 1).get("batches", 0)
    t0 = time.time()
    actors[1] = actor_p(1)
    t_back, s = W.wait("actor 1's batches again", lambda s: actor(s, 1).get("batches", 0) > b0)
    rows.append(dict(fault="kill -9 of an actor", detected_s=round(t_gone, 2),
                     learner_updates_while_gone=u1 - u0, rejoined_s=round(t_back, 2),
                     lag_on_rejoin=actor(s, 1).get("lag"),
                     lost="the episodes the actor had under way; nothing the learner held"))
    print(rows[-1])

    # 2. kill -9 of the learner, then a successor on the same folder and endpoint.
    s = W.now()
    u_kill = learner_value(s, "uav_updates")
    inc0 = s.get("incarnation")
    L.kill()
    L.wait()
    t_wait, _ = W.wait("the actors waiting for a learner",
                       lambda s: all(s["status"].get(f"actor/{i}", {}).get("detail") == "waiting for a learner" for i in (0, 1)), 60)
    L = learner()
    t_back, s = W.wait("the successor's flow control", lambda s: s.get("incarnation") not in (None, inc0), 600)
    resumed = learner_value(s, "uav_updates")
    t2, s2 = W.wait("both actors feeding the successor",
                    lambda s: len(alive(s, "actor")) == 2 and all((actor(s, i).get("lag") or 99) < 50 for i in (0, 1))
                    and learner_value(s, "uav_updates") > resumed + 20, 600)
    rows.append(dict(fault="kill -9 of the learner, restarted on its folder", actors_waiting_after_s=round(t_wait, 2),
                     updates_at_kill=u_kill,
                     resumed_at_updates=resumed, updates_lost=u_kill - resumed,
                     successor_training_s=round(t_back, 2), actors_following_s=round(t_back + t2, 2),
                     lost="the updates since the last checkpoint (every 200) and the steps in the replay since the last clean exit"))
    print(rows[-1])

    # 3. kill -9 of the commander, then its restart.
    def intents(s):
        return sum(k["msgs"] for k in s.get("keys", []) if k["key"].startswith("intentions/"))
    W.wait("answers from the commander", lambda s: intents(s) > 0)
    u0 = learner_value(W.now(), "uav_updates")
    C.kill()
    C.wait()
    W.wait("the commander gone", lambda s: not alive(s, "commander"))
    time.sleep(10)
    u1 = learner_value(W.now(), "uav_updates")
    i0 = intents(W.now())
    C = commander()
    t_back, s = W.wait("answers again", lambda s: intents(s) > i0)
    rows.append(dict(fault="kill -9 of the commander", learner_updates_in_10_s_without=u1 - u0,
                     answers_again_s=round(t_back, 2), lost="the requests of those 10 s: unanswered, counted by the actors (ci_unanswered)"))
    print(rows[-1])

    # 4. SIGSTOP of an actor, then SIGCONT.
    u0 = learner_value(W.now(), "uav_updates")
    lost0 = learner_value(W.now(), "bus_lost_batches")
    b0 = actor(W.now(), 0).get("batches", 0)
    actors[0].send_signal(signal.SIGSTOP)
    t0 = time.time()
    gone = None
    while time.time() - t0 < a.stop_s:
        if gone is None and 0 not in alive(W.now(), "actor"):
            gone = time.time() - t0
        time.sleep(0.1)
    u1 = learner_value(W.now(), "uav_updates")
    actors[0].send_signal(signal.SIGCONT)
    b1 = actor(W.now(), 0).get("batches", 0)
    t_back, s = W.wait("actor 0's batches after SIGCONT", lambda s: actor(s, 0).get("batches", 0) > b1)
    time.sleep(3)
    rows.append(dict(fault=f"SIGSTOP of an actor for {a.stop_s:.0f} s", learner_updates_meanwhile=u1 - u0,
                     token_withdrawn_after_s=None if gone is None else round(gone, 1),
                     batches_again_s=round(t_back, 2),
                     lost_batches=learner_value(W.now(), "bus_lost_batches") - lost0))
    print(rows[-1])

    return rows + flood_fault(a, W, L, actor_p) + stop(actors, C, L, W)


def stop(actors, C, L, W):
    for p in [*actors.values(), C, L, W.p]:
        p.kill()
    return []


def flood_fault(a, W, L, actor_p):
    """FLOOD more actors at once, for 60 s."""
    rows = []
    rss = []
    d0 = learner_value(W.now(), "bus_dropped_steps")
    s0 = learner_value(W.now(), "uav_steps")
    flood = [actor_p(10 + i) for i in range(a.flood)]
    W.wait(f"{a.flood + 2} actors alive", lambda s: len(alive(s, "actor")) == a.flood + 2, 600)
    t0 = time.time()
    while time.time() - t0 < 60:
        try:
            rss.append(int(open(f"/proc/{L.pid}/status").read().split("VmRSS:")[1].split()[0]) // 1024)
        except (OSError, IndexError, ValueError):
            pass
        time.sleep(2)
    s = W.now()
    rows.append(dict(fault=f"{a.flood + 2} actors on one learner for 60 s",
                     learner_rss_mb_first_last_max=[rss[0], rss[-1], max(rss)] if rss else None,
                     steps_in=learner_value(s, "uav_steps") - s0,
                     steps_dropped=learner_value(s, "bus_dropped_steps") - d0,
                     queue_fill=s.get("queue_fill"),
                     actors_alive_by_learner=learner_value(s, "bus_actors_alive"),
                     actors_alive_by_monitor=len(alive(s, "actor"))))
    print(rows[-1])
    for p in flood:
        p.kill()
    return rows


if __name__ == "__main__":
    main()
