"""PyTorch reference for `usg bench learner`: one PDRM-MADDPG update of six UAVs.

The same step as usg's learner: target actions, the PB-Critic regression on the joint
observation-action (6 x (OBS + 1) inputs, 128/64 ReLU), the PD-Critic regression on the
agent's own (OBS + 1 inputs, 96/64 ReLU), the actor step on
alpha1*Q_PB + alpha2*Q_PD (actor OBS -> 150 -> 50 -> 1, ReLU, tanh), Adam, soft updates
with tau = 0.01. Batch 128. OBS is `--obs` (default 15, the paper's width; usg passes the
width of its scenario 1, 19 with the UGVs' velocities).

Two forms are timed:
  * `per_agent`: six separate nn.Modules per role, looped over, as MADDPG code is usually
    written (the reference the ratio is taken against);
  * `stacked`: the six agents' parameters stacked and run with torch.baddbmm, the same
    lever usg uses.

Prints one JSON object.
"""

import argparse
import json
import time

import torch
import torch.nn as nn

N, OBS, ACT, B = 6, 15, 1, 128
GAMMA, TAU, A1, A2 = 0.98, 0.01, 0.5, 0.5


def mlp(sizes, out_act):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


def soft(target, online):
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters()):
            t.mul_(1 - TAU).add_(o, alpha=TAU)


class PerAgent:
    def __init__(self):
        self.actor = [mlp([OBS, 150, 50, ACT], nn.Tanh()) for _ in range(N)]
        self.pb = [mlp([N * (OBS + ACT), 128, 64, 1], None) for _ in range(N)]
        self.pd = [mlp([OBS + ACT, 96, 64, 1], None) for _ in range(N)]
        clone = lambda ms: [mlp_copy(m) for m in ms]
        self.actor_t, self.pb_t, self.pd_t = clone(self.actor), clone(self.pb), clone(self.pd)
        self.opt_a = [torch.optim.Adam(m.parameters(), lr=1e-3) for m in self.actor]
        self.opt_pb = [torch.optim.Adam(m.parameters(), lr=1e-4) for m in self.pb]
        self.opt_pd = [torch.optim.Adam(m.parameters(), lr=1e-4) for m in self.pd]

    def update(self, obs, act, r, team, next_obs):
        # obs [N, B, OBS], act [N, B, ACT], r [N, B, 1], team [B, 1]
        with torch.no_grad():
            next_act = torch.stack([self.actor_t[i](next_obs[i]) for i in range(N)])
            joint_next = torch.cat([next_obs.transpose(0, 1).reshape(B, -1),
                                    next_act.transpose(0, 1).reshape(B, -1)], 1)
        joint = torch.cat([obs.transpose(0, 1).reshape(B, -1),
                           act.transpose(0, 1).reshape(B, -1)], 1)
        for i in range(N):
            with torch.no_grad():
                y = team + GAMMA * self.pb_t[i](joint_next)
                y_pd = r[i] + GAMMA * self.pd_t[i](torch.cat([next_obs[i], next_act[i]], 1))
            loss = ((self.pb[i](joint) - y) ** 2).mean()
            self.opt_pb[i].zero_grad(); loss.backward(); self.opt_pb[i].step()
            loss = ((self.pd[i](torch.cat([obs[i], act[i]], 1)) - y_pd) ** 2).mean()
            self.opt_pd[i].zero_grad(); loss.backward(); self.opt_pd[i].step()
        for i in range(N):
            mu = self.actor[i](obs[i])
            acts = [act[j] if j != i else mu for j in range(N)]
            x = torch.cat([obs.transpose(0, 1).reshape(B, -1), torch.cat(acts, 1)], 1)
            q = A1 * self.pb[i](x) + A2 * self.pd[i](torch.cat([obs[i], mu], 1))
            loss = -q.mean()
            self.opt_a[i].zero_grad(); loss.backward(); self.opt_a[i].step()
        for i in range(N):
            soft(self.actor_t[i], self.actor[i])
            soft(self.pb_t[i], self.pb[i])
            soft(self.pd_t[i], self.pd[i])


def mlp_copy(m):
    import copy
    c = copy.deepcopy(m)
    for p in c.parameters():
        p.requires_grad_(False)
    return c


class Stacked(nn.Module):
    def __init__(self, sizes, out_tanh):
        super().__init__()
        self.w = nn.ParameterList()
        self.b = nn.ParameterList()
        for i in range(len(sizes) - 1):
            bound = sizes[i] ** -0.5
            self.w.append(nn.Parameter(torch.empty(N, sizes[i], sizes[i + 1]).uniform_(-bound, bound)))
            self.b.append(nn.Parameter(torch.empty(N, 1, sizes[i + 1]).uniform_(-bound, bound)))
        self.out_tanh = out_tanh

    def forward(self, x):
        last = len(self.w) - 1
        for k, (w, b) in enumerate(zip(self.w, self.b)):
            x = torch.baddbmm(b, x, w)
            if k < last:
                x = torch.relu(x)
        return torch.tanh(x) if self.out_tanh else x


class StackedAll:
    def __init__(self):
        self.actor = Stacked([OBS, 150, 50, ACT], True)
        self.pb = Stacked([N * (OBS + ACT), 128, 64, 1], False)
        self.pd = Stacked([OBS + ACT, 96, 64, 1], False)
        self.actor_t, self.pb_t, self.pd_t = (mlp_copy(m) for m in (self.actor, self.pb, self.pd))
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=1e-3)
        self.opt_pb = torch.optim.Adam(self.pb.parameters(), lr=1e-4)
        self.opt_pd = torch.optim.Adam(self.pd.parameters(), lr=1e-4)
        mask = torch.zeros(N, 1, N * ACT)
        for i in range(N):
            mask[i, 0, i] = 1.0
        self.mask = mask

    def joint(self, obs, act):
        j = lambda t: t.transpose(0, 1).reshape(1, B, -1).expand(N, B, -1)
        return torch.cat([j(obs), j(act)], 2)

    def update(self, obs, act, r, team, next_obs):
        with torch.no_grad():
            next_act = self.actor_t(next_obs)
            y = team.unsqueeze(0) + GAMMA * self.pb_t(self.joint(next_obs, next_act))
            y_pd = r + GAMMA * self.pd_t(torch.cat([next_obs, next_act], 2))
        loss = ((self.pb(self.joint(obs, act)) - y) ** 2).mean()
        self.opt_pb.zero_grad(); loss.backward(); self.opt_pb.step()
        loss = ((self.pd(torch.cat([obs, act], 2)) - y_pd) ** 2).mean()
        self.opt_pd.zero_grad(); loss.backward(); self.opt_pd.step()
        mu = self.actor(obs)
        x = self.joint(obs, act)
        acts = x[:, :, N * OBS:] * (1 - self.mask) + mu.repeat(1, 1, N) * self.mask
        q = A1 * self.pb(torch.cat([x[:, :, :N * OBS], acts], 2)) + A2 * self.pd(torch.cat([obs, mu], 2))
        loss = -q.mean()
        self.opt_a.zero_grad(); loss.backward(); self.opt_a.step()
        soft(self.actor_t, self.actor)
        soft(self.pb_t, self.pb)
        soft(self.pd_t, self.pd)


class Net(nn.Module):
    """A stack of N networks, any activations; `agent(i, x)` runs network i alone."""

    def __init__(self, sizes, hidden, out):
        super().__init__()
        self.w = nn.ParameterList()
        self.b = nn.ParameterList()
        for i in range(len(sizes) - 1):
            bound = sizes[i] ** -0.5
            self.w.append(nn.Parameter(torch.empty(N, sizes[i], sizes[i + 1]).uniform_(-bound, bound)))
            self.b.append(nn.Parameter(torch.empty(N, 1, sizes[i + 1]).uniform_(-bound, bound)))
        self.hidden, self.out = hidden, out

    def run(self, x, ws, bs):
        last = len(ws) - 1
        for k, (w, b) in enumerate(zip(ws, bs)):
            x = torch.baddbmm(b, x, w)
            x = self.out(x) if k == last else self.hidden(x)
        return x

    def forward(self, x):
        return self.run(x, self.w, self.b)

    def agent(self, i, x):
        return self.run(x, [w[i:i + 1] for w in self.w], [b[i:i + 1] for b in self.b])


G, E = 8, 32
leaky = lambda x: torch.nn.functional.leaky_relu(x, 0.01)
ident = lambda x: x


class Ale(nn.Module):
    """usg's ALE policy (policy/src/ale.rs): Z, W_ML, the read gate, the write and its two
    gates over a channel the agents take in turn, M_env, M_pol, P_bal. Input [N, B, OBS + G]."""

    def __init__(self):
        super().__init__()
        ng = 2
        ugv_end = 5 + 4 * ng
        self.obs = OBS
        self.env_cols = list(range(5)) + [ugv_end, ugv_end + 1]
        self.pol_cols = list(range(5, ugv_end)) + list(range(ugv_end + 2, OBS))
        self.z = Net([OBS, 64, E], leaky, torch.tanh)
        self.ml = Net([E, E], ident, ident)
        self.re = Net([2 * E + G, G], ident, torch.sigmoid)
        self.wr = Net([E + G, G], ident, torch.tanh)
        self.ko = Net([E + G, G], ident, torch.sigmoid)
        self.kp = Net([E + G, G], ident, torch.sigmoid)
        self.env = Net([len(self.env_cols) + 2 * G, 64, 32, ACT], leaky, torch.tanh)
        self.pol = Net([len(self.pol_cols) + 2 * G, 64, 32, ACT], leaky, torch.tanh)
        self.bal = Net([2 * ACT + 2 * G, 32, ACT], leaky, torch.tanh)

    def forward(self, x):
        o, g = x[:, :, :self.obs], x[0:1, :, self.obs:]
        s = self.z(o)
        v = self.ml(s)
        read, write = [], []
        for i in range(N):
            si, vi = s[i:i + 1], v[i:i + 1]
            read.append(self.re.agent(i, torch.cat([si, vi, g], 2)) * g)
            sg = torch.cat([si, g], 2)
            g = (self.ko.agent(i, sg) * self.wr.agent(i, sg) + self.kp.agent(i, sg) * g).clamp(-1, 1)
            write.append(g)
        re, wr = torch.cat(read, 0), torch.cat(write, 0)
        a_env = self.env(torch.cat([o[:, :, self.env_cols], re, wr], 2))
        a_pol = self.pol(torch.cat([o[:, :, self.pol_cols], re, wr], 2))
        return self.bal(torch.cat([a_env, a_pol, re, wr], 2))


class AcsAcl(StackedAll):
    """The PDRM-MADDPG step with the ALE policy as the actors; observations carry the
    channel (OBS + G per agent), as usg's replay stores them."""

    def __init__(self):
        global OBS
        OBS += G
        super().__init__()
        OBS -= G
        self.actor = Ale()
        self.actor_t = mlp_copy(self.actor)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=1e-3)

    def update(self, obs, act, r, team, next_obs):
        global OBS
        OBS += G
        try:
            super().update(obs, act, r, team, next_obs)
        finally:
            OBS -= G


def rate(learner, seconds, extra=0):
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(N, B, OBS + extra, generator=g) * 2 - 1
    next_obs = torch.rand(N, B, OBS + extra, generator=g) * 2 - 1
    act = torch.rand(N, B, ACT, generator=g) * 2 - 1
    r = torch.rand(N, B, 1, generator=g)
    team = torch.rand(B, 1, generator=g)
    for _ in range(10):
        learner.update(obs, act, r, team, next_obs)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        learner.update(obs, act, r, team, next_obs)
        n += 1
    return n / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--obs", type=int, default=15)
    ap.add_argument("--ale", action="store_true", help="also time the ACS-ACL step (ALE actors)")
    a = ap.parse_args()
    global OBS
    OBS = a.obs
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    out = {
        "torch": torch.__version__,
        "threads": a.threads,
        "obs": OBS,
        "per_agent_updates_per_s": rate(PerAgent(), a.seconds),
        "stacked_updates_per_s": rate(StackedAll(), a.seconds),
    }
    if a.ale:
        out["acs_acl_updates_per_s"] = rate(AcsAcl(), a.seconds, extra=G)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
