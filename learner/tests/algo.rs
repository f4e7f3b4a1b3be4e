use burn::tensor::Device;
use usg_bus_schema::{Team, TransitionBatch, Volition};
use usg_learner::maddpg::{CriticInput, CriticReward, Hyper, Minibatch, TeamLearner, TeamSpec};
use usg_learner::replay::Replay;
use usg_policy::TeamPolicy;
use usg_sim::rng::Rng;

/// A one-step game: agent i is paid −(a_i − target_i)², there is no future (γ = 0).
/// Every variant of the learner must find each agent's own target, which also checks that
/// a joint critic's actor gradient reaches agent i through its own action slot only.
fn one_step_batch(n: usize, targets: &[f32], rng: &mut Rng, steps: usize) -> TransitionBatch {
    let o = 3;
    let mut b = TransitionBatch {
        steps: steps as u32,
        ..TransitionBatch::empty(Team::Uav, 0, n, o, 1)
    };
    for _ in 0..steps {
        let mut team = 0.0;
        for target in targets.iter().take(n) {
            for _ in 0..o {
                b.obs.push(rng.symmetric_f32());
                b.next_obs.push(rng.symmetric_f32());
            }
            let a = rng.symmetric_f32();
            b.act.push(a);
            let r = -(a - target).powi(2);
            b.reward.push(r);
            team += r;
        }
        b.team_reward.push(team);
        b.terminal.push(false);
        b.volition.push(Volition::Autonomous);
    }
    b
}

fn learned_actions(spec: TeamSpec, targets: &[f32]) -> Vec<f32> {
    let dev = Device::flex();
    let n = spec.n;
    let hyper = Hyper {
        gamma: 0.0,
        critic_lr: 3e-3,
        actor_lr: 1e-3,
        ..Hyper::default()
    };
    let mut l = TeamLearner::new(spec, hyper, 3, &dev);
    let mut rng = Rng::new(1, 2);
    let mut pool = Replay::new(4096, n, 3, 1, 9);
    pool.insert(&one_step_batch(n, targets, &mut rng, 4096))
        .unwrap();
    let mut mb = Minibatch::default();
    for _ in 0..600 {
        pool.sample(64, &mut mb);
        let s = l.update(&mb);
        assert!(s.critic_loss.is_finite() && s.actor_q.is_finite());
    }
    mean_actions(&l.weights(Team::Uav, 1), n, &mut rng)
}

/// The one-step game's targets: each of three agents is paid for acting at its own value.
const ONE_STEP_TARGETS: [f32; 3] = [0.5, -0.3, 0.1];

/// A learner of `spec` with `hyper`, and a pool of 4,096 steps of the one-step game.
fn one_step_game(spec: &TeamSpec, hyper: Hyper, dev: &Device) -> (TeamLearner, Rng, Replay) {
    let a = TeamLearner::new(spec.clone(), hyper, 1, dev);
    let mut rng = Rng::new(4, 4);
    let mut pool = Replay::new(4096, 3, 3, 1, 5);
    pool.insert(&one_step_batch(3, &ONE_STEP_TARGETS, &mut rng, 4096))
        .unwrap();
    (a, rng, pool)
}

/// Each agent's mean action over 200 random observations of the one-step game, for the
/// policy in `w`.
fn mean_actions(w: &usg_bus_schema::Weights, n: usize, rng: &mut Rng) -> Vec<f32> {
    let p = TeamPolicy::from_weights(w, (n, 3, 1)).unwrap();
    let mut mean = vec![0.0; n];
    let mut out = vec![0.0; n];
    for _ in 0..200 {
        let obs: Vec<f32> = (0..n * 3).map(|_| rng.symmetric_f32()).collect();
        p.act(&obs, &mut out);
        for i in 0..n {
            mean[i] += out[i] / 200.0;
        }
    }
    mean
}

fn spec(algo: &str, input: CriticInput, reward: CriticReward, pd: bool) -> TeamSpec {
    TeamSpec {
        algo: algo.into(),
        n: 3,
        obs_dim: 3,
        act_dim: 1,
        critic_input: input,
        critic_reward: reward,
        pd_critic: pd,
    }
}

#[test]
fn every_variant_learns_a_one_step_game() {
    let targets = [0.5, -0.3, 0.1];
    for s in [
        spec(
            "maddpg",
            CriticInput::Joint,
            CriticReward::TeamPlusOwn,
            false,
        ),
        spec("pdrm-maddpg", CriticInput::Joint, CriticReward::Team, true),
        spec("il-ddpg", CriticInput::Local, CriticReward::Own, false),
    ] {
        let name = s.algo.clone();
        let got = learned_actions(s, &targets);
        for i in 0..3 {
            assert!(
                (got[i] - targets[i]).abs() < 0.15,
                "{name}: agent {i} acts {:.3}, its optimum is {}",
                got[i],
                targets[i]
            );
        }
    }
}

#[test]
fn state_round_trips_and_training_continues_identically() {
    let dev = Device::flex();
    let s = spec("pdrm-maddpg", CriticInput::Joint, CriticReward::Team, true);
    let mut a = TeamLearner::new(s.clone(), Hyper::default(), 1, &dev);
    let mut rng = Rng::new(4, 4);
    let mut pool = Replay::new(512, 3, 3, 1, 5);
    pool.insert(&one_step_batch(3, &[0.0; 3], &mut rng, 512))
        .unwrap();
    let mut mb = Minibatch::default();
    for _ in 0..5 {
        pool.sample(32, &mut mb);
        a.update(&mb);
    }
    let (t, steps) = a.state();
    let mut b = TeamLearner::new(s, Hyper::default(), 99, &dev);
    b.load_state(&t, &steps).unwrap();
    assert_eq!(steps, vec![5, 5, 5]);
    pool.sample(32, &mut mb);
    let sa = a.update(&mb);
    let sb = b.update(&mb);
    assert_eq!(sa.critic_loss, sb.critic_loss);
    assert_eq!(a.weights(Team::Uav, 1), b.weights(Team::Uav, 1));
    // A state missing a tensor is refused.
    let mut t2 = t.clone();
    t2.retain(|x| x.name != "pd_opt.v.3");
    assert!(b.load_state(&t2, &steps).is_err());
}

#[test]
fn replay_wraps_and_refuses_other_shapes() {
    let mut rng = Rng::new(7, 7);
    let mut pool = Replay::new(100, 3, 3, 1, 1);
    for _ in 0..3 {
        pool.insert(&one_step_batch(3, &[0.0; 3], &mut rng, 40))
            .unwrap();
    }
    assert_eq!(pool.len(), 100);
    let wrong = one_step_batch(2, &[0.0; 2], &mut rng, 5);
    let e = pool.insert(&wrong).unwrap_err();
    assert!(e.contains("(2, 3, 1)"), "{e}");
    let mut nan = one_step_batch(3, &[0.0; 3], &mut rng, 5);
    nan.obs[4] = f32::NAN;
    assert!(pool.insert(&nan).is_err());
    assert_eq!(pool.len(), 100);
    let mut mb = Minibatch::default();
    pool.sample(16, &mut mb);
    assert_eq!(mb.obs.len(), 3 * 16 * 3);
    assert_eq!(mb.reward.len(), 3 * 16);
    // Agent-major layout: each sample's team reward is the sum of its agents' rewards.
    for j in 0..16 {
        let sum: f32 = (0..3).map(|i| mb.reward[i * 16 + j]).sum();
        assert!((sum - mb.team_reward[j]).abs() < 1e-5);
    }
}

#[test]
fn insertion_across_the_ring_end_keeps_every_step() {
    // A pool of 10 holding steps 0..25 inserted in batches of 7: it must hold steps 15..25,
    // each intact. Step t carries the value t in every field.
    let mut pool = Replay::new(10, 1, 1, 1, 3);
    let mut t = 0;
    while t < 25 {
        let steps = 7.min(25 - t);
        let v: Vec<f32> = (t..t + steps).map(|x| x as f32).collect();
        let b = TransitionBatch {
            team: Team::Uav,
            actor_id: 0,
            policy_version: 0,
            seq: 0,
            steps: steps as u32,
            n_agents: 1,
            obs_dim: 1,
            act_dim: 1,
            obs: v.clone(),
            act: v.clone(),
            reward: v.clone(),
            team_reward: v.clone(),
            next_obs: v.clone(),
            terminal: vec![false; steps],
            volition: vec![Volition::Autonomous; steps],
        };
        pool.insert(&b).unwrap();
        t += steps;
    }
    assert_eq!(pool.len(), 10);
    let mut mb = Minibatch::default();
    pool.sample(400, &mut mb);
    let mut seen = std::collections::BTreeSet::new();
    for j in 0..400 {
        let x = mb.obs[j];
        assert!(
            mb.act[j] == x && mb.reward[j] == x && mb.next_obs[j] == x && mb.team_reward[j] == x
        );
        seen.insert(x as u32);
    }
    assert_eq!(seen, (15..25).collect());
}

#[test]
fn replay_survives_a_save_and_restore_and_refuses_bad_files() {
    let dir = std::env::temp_dir().join(format!("usg-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("replay-uav.bin");
    let mut rng = Rng::new(9, 9);
    // 130 steps through a ring of 100: it wraps, and the file must hold the newest 100
    // in insertion order.
    let mut pool = Replay::new(100, 3, 3, 1, 1);
    for _ in 0..13 {
        pool.insert(&one_step_batch(3, &[0.2, -0.1, 0.5], &mut rng, 10))
            .unwrap();
    }
    assert_eq!(pool.save(&path).unwrap(), 100);
    let bytes = std::fs::read(&path).unwrap();
    let mut back = Replay::new(100, 3, 3, 1, 1);
    assert_eq!(back.restore(&path).unwrap(), 100);
    assert_eq!(back.len(), 100);
    // The restored pool writes the same file: same steps, same order, same stamps.
    let again = dir.join("again.bin");
    back.save(&again).unwrap();
    assert_eq!(std::fs::read(&again).unwrap(), bytes);
    // A smaller pool keeps the newest steps: the tail of the file.
    let mut small = Replay::new(40, 3, 3, 1, 1);
    assert_eq!(small.restore(&path).unwrap(), 40);
    small.save(&again).unwrap();
    let small_bytes = std::fs::read(&again).unwrap();
    let head = 4 + 2 + 5 * 8;
    let rec = (bytes.len() - head) / 100;
    assert_eq!(small_bytes[head..], bytes[bytes.len() - 40 * rec..]);
    // Into a pool two columns wider (a channel after each agent's observation): the same
    // steps, each observation followed by zeros; a pad that does not fit is refused.
    let mut wide = Replay::new(100, 3, 5, 1, 1);
    assert_eq!(wide.restore_padded(&path, 2).unwrap(), 100);
    let (mut mb_n, mut mb_w) = (Minibatch::default(), Minibatch::default());
    let mut narrow = Replay::new(100, 3, 3, 1, 1);
    narrow.restore(&path).unwrap();
    narrow.sample(16, &mut mb_n);
    wide.sample(16, &mut mb_w);
    for (n, w) in [(&mb_n.obs, &mb_w.obs), (&mb_n.next_obs, &mb_w.next_obs)] {
        for (rn, rw) in n.chunks_exact(3).zip(w.chunks_exact(5)) {
            assert_eq!(rn, &rw[..3]);
            assert_eq!(&rw[3..], &[0.0, 0.0]);
        }
    }
    assert_eq!(mb_n.act, mb_w.act);
    assert_eq!(mb_n.team_reward, mb_w.team_reward);
    let e = Replay::new(100, 3, 5, 1, 1)
        .restore_padded(&path, 1)
        .unwrap_err();
    assert!(e.contains("before its 1-wide channel"), "{e}");
    let e = Replay::new(100, 3, 2, 1, 1)
        .restore_padded(&path, 2)
        .unwrap_err();
    assert!(e.contains("leaves none"), "{e}");
    // Refused, naming the fault, and nothing inserted: another shape, a truncated file,
    // a non-finite value, not a replay file at all.
    let mut other = Replay::new(100, 2, 3, 1, 1);
    let e = other.restore(&path).unwrap_err();
    assert!(e.contains("(2, 3, 1)") && e.contains("(3, 3, 1)"), "{e}");
    let bad = dir.join("bad.bin");
    std::fs::write(&bad, &bytes[..bytes.len() - 3]).unwrap();
    let mut fresh = Replay::new(100, 3, 3, 1, 1);
    let e = fresh.restore(&bad).unwrap_err();
    assert!(e.contains("bytes"), "{e}");
    let mut nan = bytes.clone();
    nan[head + 4 * 5..head + 4 * 6].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&bad, &nan).unwrap();
    let e = fresh.restore(&bad).unwrap_err();
    assert!(e.contains("non-finite"), "{e}");
    std::fs::write(
        &bad,
        b"not a replay file, not at all, no, not one bit of it",
    )
    .unwrap();
    let e = fresh.restore(&bad).unwrap_err();
    assert!(e.contains("magic"), "{e}");
    assert_eq!(fresh.len(), 0);
    std::fs::remove_dir_all(&dir).ok();
}

/// A four-state chain, observed one-hot, with rewards 1, 2, 3, 4 whatever the action; after
/// state 3 it either wraps to state 0 or ends (`not_done` = 0). The critic must learn
/// Q(s_k) = r_k + γ·Q(s_{k+1}) through its target network and the target actor, with
/// `next_obs` of each step the observation of the next state.
fn chain_batch(rng: &mut Rng, steps: usize, ends: bool) -> TransitionBatch {
    let one_hot = |k: usize| {
        (0..4)
            .map(|j| if j == k { 1.0 } else { 0.0 })
            .collect::<Vec<f32>>()
    };
    let mut b = TransitionBatch {
        team: Team::Ugv,
        actor_id: 0,
        policy_version: 0,
        seq: 0,
        steps: steps as u32,
        n_agents: 1,
        obs_dim: 4,
        act_dim: 1,
        obs: vec![],
        act: vec![],
        reward: vec![],
        team_reward: vec![],
        next_obs: vec![],
        terminal: vec![],
        volition: vec![],
    };
    for t in 0..steps {
        let k = t % 4;
        b.obs.extend(one_hot(k));
        b.next_obs.extend(one_hot((k + 1) % 4));
        b.act.push(rng.symmetric_f32());
        b.reward.push((k + 1) as f32);
        b.team_reward.push(0.0);
        b.terminal.push(ends && k == 3);
        b.volition.push(Volition::Autonomous);
    }
    b
}

/// The critic's value of each chain state (mean over a few actions).
fn chain_q(l: &TeamLearner) -> Vec<f32> {
    let critic =
        usg_policy::InferenceMlp::from_bus(&l.critic_config(), &l.critic_tensors(), "pb").unwrap();
    (0..4)
        .map(|k| {
            let mut q = 0.0;
            for a in [-0.5f32, 0.0, 0.5] {
                let mut x = vec![0.0f32; 5];
                x[k] = 1.0;
                x[4] = a;
                let mut out = [0.0f32];
                critic.forward(0, &x, &mut out);
                q += out[0] / 3.0;
            }
            q
        })
        .collect()
}

#[test]
fn critic_learns_a_known_multi_step_value_through_its_targets() {
    let gamma = 0.8f32;
    for ends in [false, true] {
        // The analytic values: Q_k = r_k + γ Q_{k+1}, with Q_4 = Q_0 (wrap) or 0 (end).
        let r = [1.0f32, 2.0, 3.0, 4.0];
        let want: Vec<f32> = if ends {
            let mut q = [0.0f32; 4];
            q[3] = r[3];
            for k in (0..3).rev() {
                q[k] = r[k] + gamma * q[k + 1];
            }
            q.to_vec()
        } else {
            let g4 = gamma.powi(4);
            (0..4)
                .map(|k| {
                    (0..4)
                        .map(|j| gamma.powi(j) * r[(k + j as usize) % 4])
                        .sum::<f32>()
                        / (1.0 - g4)
                })
                .collect()
        };
        let hyper = Hyper {
            gamma,
            tau: 0.05,
            critic_lr: 3e-3,
            actor_lr: 0.0,
            ..Hyper::default()
        };
        let spec = TeamSpec {
            algo: "il-ddpg".into(),
            n: 1,
            obs_dim: 4,
            act_dim: 1,
            critic_input: CriticInput::Local,
            critic_reward: CriticReward::Own,
            pd_critic: false,
        };
        let mut l = TeamLearner::new(spec, hyper, 5, &Device::flex());
        let mut rng = Rng::new(2, 3);
        let mut pool = Replay::new(2048, 1, 4, 1, 4);
        pool.insert(&chain_batch(&mut rng, 2048, ends)).unwrap();
        let mut mb = Minibatch::default();
        for _ in 0..3000 {
            pool.sample(64, &mut mb);
            l.update(&mb);
        }
        let got = chain_q(&l);
        for k in 0..4 {
            assert!(
                (got[k] - want[k]).abs() < 0.1 * want[k],
                "ends {ends}: Q(s{k}) = {:.3}, analytic {:.3} (all: {got:?} vs {want:?})",
                got[k],
                want[k]
            );
        }
    }
}

/// Each agent of a stack gets the gradient of its own loss: three identical agents on
/// identical data report the single agent's gradient norm and take its clipped step.
#[test]
fn stacked_agents_are_trained_and_clipped_as_if_alone() {
    let dev = Device::flex();
    let hyper = Hyper {
        max_grad_norm: 0.01,
        ..Hyper::default()
    };
    let spec = |n: usize| TeamSpec {
        algo: "il-ddpg".into(),
        n,
        obs_dim: 3,
        act_dim: 1,
        critic_input: CriticInput::Local,
        critic_reward: CriticReward::Own,
        pd_critic: false,
    };
    let mut one = TeamLearner::new(spec(1), hyper, 8, &dev);
    let mut three = TeamLearner::new(spec(3), hyper, 9, &dev);
    // The three-agent stack starts as three copies of the single agent.
    let (t, steps) = one.state();
    let tiled: Vec<usg_bus_schema::Tensor> = t
        .iter()
        .map(|x| {
            let mut y = x.clone();
            y.shape[0] = 3;
            y.data = x.data.repeat(3);
            y
        })
        .collect();
    three.load_state(&tiled, &steps).unwrap();
    let mut rng = Rng::new(5, 5);
    let mut pool = Replay::new(256, 1, 3, 1, 6);
    pool.insert(&one_step_batch(1, &[0.4], &mut rng, 256))
        .unwrap();
    let mut mb1 = Minibatch::default();
    pool.sample(32, &mut mb1);
    let mb3 = Minibatch {
        batch: 32,
        obs: mb1.obs.repeat(3),
        act: mb1.act.repeat(3),
        reward: mb1.reward.repeat(3),
        team_reward: mb1.team_reward.clone(),
        next_obs: mb1.next_obs.repeat(3),
        not_done: mb1.not_done.clone(),
    };
    let s1 = one.update(&mb1);
    let s3 = three.update(&mb3);
    let close = |a: f32, b: f32| (a - b).abs() <= 1e-4 * a.abs().max(1e-3);
    assert!(
        close(s1.critic_grad_norm, s3.critic_grad_norm),
        "{s1:?} {s3:?}"
    );
    assert!(
        close(s1.actor_grad_norm, s3.actor_grad_norm),
        "{s1:?} {s3:?}"
    );
    // Both clipped (the norms are above 0.01) and stepped alike.
    assert!(
        s1.critic_grad_norm > 0.01 && s1.actor_grad_norm > 0.01,
        "{s1:?}"
    );
    let w1 = one.weights(Team::Ugv, 1);
    let w3 = three.weights(Team::Ugv, 1);
    for (a, b) in w1.tensors.iter().zip(&w3.tensors) {
        for (k, x) in b.data.iter().enumerate() {
            let y = a.data[k % a.data.len()];
            assert!((x - y).abs() < 1e-5, "{}: {x} vs {y}", a.name);
        }
    }
}

#[test]
fn presets_and_overrides() {
    use usg_learner::LearnerConfig;
    let d = LearnerConfig::from_toml("").unwrap();
    assert_eq!(d, LearnerConfig::default());
    let p = LearnerConfig::from_toml("preset = \"paper\"\n[uav]\nactor_lr = 0.002\n").unwrap();
    assert_eq!(p.replay_capacity, 36_000);
    assert_eq!(p.uav.gamma, 0.98);
    assert_eq!(p.uav.critic_lr, 1e-4);
    assert_eq!(p.uav.actor_lr, 0.002);
    assert_eq!(p.ugv.actor_lr, 1e-3);
    assert_eq!((p.uav.alpha1, p.uav.alpha2), (1.0, 1.0));
    let e = LearnerConfig::from_toml("preset = \"fast\"\n").unwrap_err();
    assert!(e.contains("`preset`") && e.contains("paper"), "{e}");
    let e = LearnerConfig::from_toml("[uav]\npolicy_delay = 0\n").unwrap_err();
    assert!(e.contains("uav.policy_delay"), "{e}");
    let e = LearnerConfig::from_toml("[uav]\nbogus = 1\n").unwrap_err();
    assert!(e.contains("bogus"), "{e}");
    // The UGVs' own update rate: the shared one unless given.
    use usg_bus_schema::Team;
    assert_eq!(d.updates_per_step_of(Team::Ugv), d.updates_per_step);
    let r = LearnerConfig::from_toml("ugv_updates_per_step = 0.03125\n").unwrap();
    assert_eq!(r.updates_per_step_of(Team::Ugv), 0.03125);
    assert_eq!(r.updates_per_step_of(Team::Uav), 0.125);
    let e = LearnerConfig::from_toml("ugv_updates_per_step = 0\n").unwrap_err();
    assert!(e.contains("ugv_updates_per_step"), "{e}");
}

#[test]
fn td3_levers_round_trip_and_learn_the_one_step_game() {
    let dev = Device::flex();
    let s = spec("pdrm-maddpg", CriticInput::Joint, CriticReward::Team, true);
    let hyper = Hyper {
        twin_critics: true,
        target_noise: 0.2,
        policy_delay: 2,
        action_l2: 0.01,
        gamma: 0.0,
        critic_lr: 3e-3,
        actor_lr: 1e-3,
        ..Hyper::default()
    };
    let targets = ONE_STEP_TARGETS;
    let (mut a, mut rng, mut pool) = one_step_game(&s, hyper, &dev);
    let mut mb = Minibatch::default();
    let mut stepped = 0.0;
    for _ in 0..1200 {
        pool.sample(64, &mut mb);
        stepped += a.update(&mb).actor_stepped;
    }
    assert_eq!(stepped, 600.0, "the actor steps every second update");
    let (t, steps) = a.state();
    // Actor, PB, PB twin, PD, PD twin.
    assert_eq!(steps, vec![600, 1200, 1200, 1200, 1200]);
    assert!(t.iter().any(|x| x.name.starts_with("pb2_target.")));
    let mut b = TeamLearner::new(s, hyper, 1, &dev);
    b.load_state(&t, &steps).unwrap();
    b.updates = a.updates;
    pool.sample(32, &mut mb);
    let (sa, sb) = (a.update(&mb), b.update(&mb));
    assert_eq!(sa.critic_loss, sb.critic_loss);
    assert_eq!(a.weights(Team::Uav, 1), b.weights(Team::Uav, 1));
    let mean = mean_actions(&a.weights(Team::Uav, 1), 3, &mut rng);
    for i in 0..3 {
        assert!((mean[i] - targets[i]).abs() < 0.15, "agent {i}: {mean:?}");
    }
}

#[test]
fn averaged_actors_are_the_deployed_policy_and_survive_a_checkpoint() {
    use usg_learner::checkpoint::TeamState;
    let dev = Device::flex();
    let s = spec("pdrm-maddpg", CriticInput::Joint, CriticReward::Team, true);
    let rate = 0.01;
    let hyper = Hyper {
        actor_average: rate,
        gamma: 0.0,
        critic_lr: 3e-3,
        actor_lr: 1e-3,
        ..Hyper::default()
    };
    let targets = ONE_STEP_TARGETS;
    let (mut a, mut rng, mut pool) = one_step_game(&s, hyper, &dev);
    let mut mb = Minibatch::default();
    let online = |l: &TeamLearner| -> Vec<Vec<f32>> {
        let (t, _) = l.state();
        t.into_iter()
            .filter(|x| x.name.starts_with("actor."))
            .map(|x| x.data)
            .collect()
    };
    let deployed = |l: &TeamLearner| -> Vec<Vec<f32>> {
        l.weights(Team::Uav, 1)
            .tensors
            .into_iter()
            .map(|x| x.data)
            .collect()
    };
    // Before any update the average is the actors; after one it has moved by `rate` of
    // the actors' step: θ̄₁ = θ₀ + rate·(θ₁ − θ₀).
    let theta0 = online(&a);
    assert_eq!(deployed(&a), theta0);
    pool.sample(64, &mut mb);
    a.update(&mb);
    let theta1 = online(&a);
    let avg1 = deployed(&a);
    let mut moved = 0.0f32;
    for ((t0, t1), m) in theta0.iter().zip(&theta1).zip(&avg1) {
        for ((x0, x1), y) in t0.iter().zip(t1).zip(m) {
            let want = x0 + rate * (x1 - x0);
            assert!((y - want).abs() < 1e-6, "average {y}, expected {want}");
            moved = moved.max((x1 - x0).abs());
        }
    }
    assert!(moved > 0.0, "the actors did not move");
    for _ in 0..1500 {
        pool.sample(64, &mut mb);
        a.update(&mb);
    }
    assert_ne!(
        deployed(&a),
        online(&a),
        "the deployed policy is the average"
    );
    // A checkpoint's policy (what `usg eval` loads) is the average; a resumed learner
    // deploys the same one.
    let (t, steps) = a.state();
    let state = TeamState {
        spec: s.clone(),
        tensors: t.clone(),
        opt_steps: steps.clone(),
    };
    assert_eq!(state.weights(Team::Uav, 1), a.weights(Team::Uav, 1));
    let mut b = TeamLearner::new(s.clone(), hyper, 7, &dev);
    b.load_state(&t, &steps).unwrap();
    assert_eq!(b.weights(Team::Uav, 1), a.weights(Team::Uav, 1));
    // Without averaging, a checkpoint's policy is the actors themselves.
    let plain = TeamLearner::new(s.clone(), Hyper::default(), 1, &dev);
    let (t, steps) = plain.state();
    let state = TeamState {
        spec: s,
        tensors: t,
        opt_steps: steps,
    };
    assert_eq!(state.weights(Team::Uav, 1), plain.weights(Team::Uav, 1));
    // And the average has learned the game.
    let mean = mean_actions(&a.weights(Team::Uav, 1), 3, &mut rng);
    for i in 0..3 {
        assert!((mean[i] - targets[i]).abs() < 0.15, "agent {i}: {mean:?}");
    }
}

#[test]
fn validation_plays_the_current_ugvs_only_once_they_have_learned() {
    use std::sync::Arc;
    use usg_learner::validate::{Candidate, validate};
    let dev = Device::flex();
    let mut sc = usg_sim::Scenario::default();
    sc.episode.steps = 30;
    let uav = TeamLearner::new(
        usg_learner::uav_spec(usg_learner::UavAlgo::PdrmMaddpg, &sc),
        Hyper::default(),
        1,
        &dev,
    );
    let ugv = TeamLearner::new(usg_learner::ugv_spec(&sc), Hyper::default(), 2, &dev);
    let policy = |l: &TeamLearner, team| {
        let s = &l.spec;
        Arc::new(
            TeamPolicy::from_weights(&l.weights(team, 1), (s.n, s.obs_dim, s.act_dim)).unwrap(),
        )
    };
    let candidate = |play_self| Candidate {
        updates: 7,
        uav: policy(&uav, Team::Uav),
        ugv: policy(&ugv, Team::Ugv),
        play_self,
        critic: usg_policy::InferenceMlp::from_bus(
            &uav.critic_config(),
            &uav.critic_tensors(),
            "pb",
        )
        .unwrap(),
        spec: uav.spec.clone(),
        gamma: 0.99,
    };
    let fixed = validate(&sc, &candidate(false), 4, 100);
    assert_eq!(fixed.win_self, None, "{fixed:?}");
    let both = validate(&sc, &candidate(true), 4, 100);
    assert!(
        both.win_self.is_some_and(|w| (0.0..=1.0).contains(&w)),
        "{both:?}"
    );
    // The games against the scripted evader are the same either way.
    assert_eq!(
        (fixed.win_scripted, fixed.q_pred),
        (both.win_scripted, both.q_pred)
    );
}

/// A one-step game only a channel solves: agent 0 sees a sign b ∈ {−1, 1}, agent 1 sees
/// nothing of it, and both are paid −(a_i − 0.6·b)². Agent 1's best action without the
/// channel is 0; with it, agent 0 writes b on its turn and agent 1 reads it on the next.
/// `algo` is `acs-acl`, `fre-ale` or `fre-ci`, each with its mode of the ALE policy.
fn channel_game(algo: &str) -> (f32, f32) {
    use usg_policy::ale::{AleHeads, AleShape};
    // The channel of the algorithms that have one (the width their weights carry).
    let (n, o, g) = (2usize, 2usize, usg_learner::ALE_CHANNEL);
    let shape = AleShape {
        n,
        obs: o,
        act: 1,
        channel: g,
        expect: 8,
        env_cols: vec![0],
        pol_cols: vec![1],
        icc: algo != "fre-ci",
        heads: if algo == "fre-ale" {
            AleHeads::Plain
        } else {
            AleHeads::Evolution
        },
    };
    let spec = TeamSpec {
        algo: algo.into(),
        n,
        obs_dim: o + g,
        act_dim: 1,
        critic_input: CriticInput::Joint,
        critic_reward: CriticReward::Own,
        pd_critic: false,
    };
    let hyper = Hyper {
        gamma: 0.0,
        critic_lr: 3e-3,
        actor_lr: 1e-3,
        ..Hyper::default()
    };
    let dev = Device::flex();
    let mut l = TeamLearner::with_actors(spec, Some(&shape), hyper, 4, &dev);
    let mut rng = Rng::new(5, 6);
    let steps = 4096;
    let mut b = one_step_batch(n, &[0.0, 0.0], &mut rng, steps);
    b.obs_dim = (o + g) as u16;
    b.obs.clear();
    b.next_obs.clear();
    b.reward.clear();
    b.team_reward.clear();
    for s in 0..steps {
        let sign = if rng.symmetric_f32() > 0.0 { 1.0 } else { -1.0 };
        let mut team = 0.0;
        for i in 0..n {
            // Agent 0: [b, noise]; agent 1: [0, noise]; then the channel the step began with.
            let seen = if i == 0 { sign } else { 0.0 };
            b.obs.extend([seen, rng.symmetric_f32()]);
            b.obs.extend(std::iter::repeat_n(0.0, g));
            b.next_obs.extend(std::iter::repeat_n(0.0, o + g));
            let r = -(b.act[s * n + i] - 0.6 * sign).powi(2);
            b.reward.push(r);
            team += r;
        }
        b.team_reward.push(team);
    }
    let mut pool = Replay::new(steps, n, o + g, 1, 9);
    pool.insert(&b).unwrap();
    let mut mb = Minibatch::default();
    for _ in 0..1500 {
        pool.sample(64, &mut mb);
        let s = l.update(&mb);
        assert!(s.critic_loss.is_finite() && s.actor_q.is_finite());
    }
    let p = TeamPolicy::from_weights(&l.weights(Team::Uav, 1), (n, o, 1)).unwrap();
    assert_eq!(p.channel(), g);
    // Agent 1's mean action when b = +1 and when b = −1.
    let mut mean = [0.0f32; 2];
    for (k, sign) in [1.0f32, -1.0].into_iter().enumerate() {
        for _ in 0..100 {
            let obs = [sign, rng.symmetric_f32(), 0.0, rng.symmetric_f32()];
            let mut ch = vec![0.0; g];
            let mut out = [0.0f32; 2];
            p.act_channel(&obs, &mut ch, &mut out);
            mean[k] += out[1] / 100.0;
        }
    }
    (mean[0], mean[1])
}

/// The ablations' channel rules, through learning: ACS-ACL's members and FRE-ALE's (ALE
/// frozen, the channel active) solve the game through the channel; FRE-CI's (the channel
/// in name only) cannot.
#[test]
fn the_channel_solves_a_game_that_needs_one_except_in_name_only() {
    for algo in ["acs-acl", "fre-ale"] {
        let (up, down) = channel_game(algo);
        assert!(
            up - down > 0.6,
            "{algo}: agent 1 acts {up:.3} when b = 1 and {down:.3} when b = −1 (optimum ±0.6)"
        );
    }
    let (up, down) = channel_game("fre-ci");
    assert!(
        (up - down).abs() < 0.1,
        "fre-ci: agent 1 cannot hear b, yet acts {up:.3} / {down:.3}"
    );
}

/// `feature_norm`: every actor and critic of the team is normalised, the published policy
/// says so, the checkpoint carries it back, and the one-step game is still learned.
#[test]
fn feature_normalised_learners_learn_and_carry_the_setting() {
    let dev = Device::flex();
    let s = spec("pdrm-maddpg", CriticInput::Joint, CriticReward::Team, true);
    let hyper = Hyper {
        feature_norm: true,
        gamma: 0.0,
        critic_lr: 3e-3,
        actor_lr: 1e-3,
        ..Hyper::default()
    };
    let targets = ONE_STEP_TARGETS;
    let (mut a, mut rng, mut pool) = one_step_game(&s, hyper, &dev);
    let mut mb = Minibatch::default();
    for _ in 0..1200 {
        pool.sample(64, &mut mb);
        a.update(&mb);
    }
    let w = a.weights(Team::Uav, 1);
    assert!(usg_policy::has_feature_norm(&w.tensors, usg_policy::ACTOR));
    let (t, steps) = a.state();
    for net in [
        "actor",
        "actor_target",
        "pb",
        "pb_target",
        "pd",
        "pd_target",
    ] {
        assert!(usg_policy::has_feature_norm(&t, net), "{net}");
    }
    // Restored into a learner configured without it, the checkpoint's setting holds.
    let mut b = TeamLearner::new(
        s,
        Hyper {
            feature_norm: false,
            ..hyper
        },
        1,
        &dev,
    );
    b.load_state(&t, &steps).unwrap();
    b.updates = a.updates;
    pool.sample(32, &mut mb);
    let (sa, sb) = (a.update(&mb), b.update(&mb));
    assert_eq!(sa.critic_loss, sb.critic_loss);
    assert_eq!(a.weights(Team::Uav, 1), b.weights(Team::Uav, 1));
    let mean = mean_actions(&a.weights(Team::Uav, 1), 3, &mut rng);
    for i in 0..3 {
        assert!((mean[i] - targets[i]).abs() < 0.15, "agent {i}: {mean:?}");
    }
}

/// Adam and the soft updates write each parameter into its own storage once nothing else
/// holds it: only the first update of a network cloned into its target (and average)
/// copies. A copy later means an autodiff graph or a tracked copy outlived its step.
#[test]
fn updates_write_the_parameters_in_place_after_the_first() {
    let dev = Device::flex();
    let pdrm = spec("pdrm-maddpg", CriticInput::Joint, CriticReward::Team, true);
    let variants = [
        ("pdrm-maddpg", Hyper::default()),
        (
            "pdrm-maddpg, twin critics, averaged actors, delay 2",
            Hyper {
                twin_critics: true,
                actor_average: 0.01,
                policy_delay: 2,
                ..Hyper::default()
            },
        ),
    ];
    for (name, hyper) in variants {
        let (mut l, _, mut pool) = one_step_game(&pdrm, hyper, &dev);
        let mut mb = Minibatch::default();
        for _ in 0..2 {
            pool.sample(32, &mut mb);
            l.update(&mb);
        }
        let after_first = l.copies();
        assert!(after_first > 0, "{name}: the clones' first updates copy");
        for _ in 0..20 {
            pool.sample(32, &mut mb);
            l.update(&mb);
        }
        assert_eq!(l.copies(), after_first, "{name}: later updates copied");
    }
}
