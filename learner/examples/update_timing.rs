//! Times TeamLearner::update for the UAVs (PDRM) and the UGVs (IL-DDPG), alone and with the
//! two teams in parallel (rayon::join), to see what the second core gives.
use std::time::Instant;
use usg_learner::maddpg::{Minibatch, TeamLearner};
use usg_learner::{UavAlgo, uav_spec, ugv_spec};
use usg_sim::Scenario;
use usg_sim::rng::Rng;

fn mb(spec: &usg_learner::maddpg::TeamSpec, batch: usize) -> Minibatch {
    let mut rng = Rng::new(5, 5);
    let mut v = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.symmetric_f32()).collect() };
    let (n, o, a) = (spec.n, spec.obs_dim, spec.act_dim);
    Minibatch {
        batch,
        obs: v(n * batch * o),
        act: v(n * batch * a),
        reward: v(n * batch),
        team_reward: v(batch),
        next_obs: v(n * batch * o),
        not_done: vec![1.0; batch],
    }
}

fn main() {
    let dev = burn::tensor::Device::flex();
    let sc = Scenario::resolve("1").unwrap();
    let us = uav_spec(UavAlgo::PdrmMaddpg, &sc);
    let gs = ugv_spec(&sc);
    let (mu, mg) = (mb(&us, 128), mb(&gs, 128));
    let h: usg_learner::maddpg::Hyper = if std::env::var("PAPER").is_ok() {
        usg_learner::maddpg::Hyper::paper()
    } else {
        Default::default()
    };
    let mut u = TeamLearner::new(us, h, 0, &dev);
    let mut g = TeamLearner::new(gs, Default::default(), 1, &dev);
    for _ in 0..20 {
        u.update(&mu);
        g.update(&mg);
    }
    let n = 300;
    let t = Instant::now();
    for _ in 0..n {
        u.update(&mu);
    }
    let tu = t.elapsed().as_secs_f64() / n as f64;
    let t = Instant::now();
    for _ in 0..n {
        g.update(&mg);
    }
    let tg = t.elapsed().as_secs_f64() / n as f64;
    let t = Instant::now();
    for _ in 0..n {
        rayon::join(|| u.update(&mu), || g.update(&mg));
    }
    let tj = t.elapsed().as_secs_f64() / n as f64;
    let t = Instant::now();
    for _ in 0..n {
        std::thread::scope(|s| {
            s.spawn(|| g.update(&mg));
            u.update(&mu);
        });
    }
    let ts = t.elapsed().as_secs_f64() / n as f64;
    println!(
        "uav {:.2} ms, ugv {:.2} ms, sum {:.2} ms; rayon::join {:.2} ms; scoped thread {:.2} ms",
        tu * 1e3,
        tg * 1e3,
        (tu + tg) * 1e3,
        tj * 1e3,
        ts * 1e3
    );
}
