//! Evaluation statistics.

use usg_sim::Scenario;
use usg_sim::eval::{EpisodeOutcome, EvalSummary, PolicySpec, wilson_interval};

#[test]
fn wilson_interval_matches_known_values() {
    let (lo, hi) = wilson_interval(5, 10);
    assert!(
        (lo - 0.2366).abs() < 1e-4 && (hi - 0.7634).abs() < 1e-4,
        "{lo} {hi}"
    );
    let (lo, hi) = wilson_interval(0, 10);
    assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-4, "{lo} {hi}");
    let (lo, hi) = wilson_interval(220, 1000);
    assert!(
        (lo - 0.1952).abs() < 1e-3 && (hi - 0.2470).abs() < 1e-3,
        "{lo} {hi}"
    );
    assert_eq!(wilson_interval(0, 0), (0.0, 1.0));
    // No wins or every one: the interval starts or ends exactly at the rate.
    for n in [1, 12, 37, 1000] {
        assert_eq!(wilson_interval(0, n).0, 0.0);
        assert_eq!(wilson_interval(n, n).1, 1.0);
    }
}

fn outcome(seed: u64, locks: &[f64], reward: f64) -> EpisodeOutcome {
    EpisodeOutcome {
        seed,
        win: !locks.is_empty(),
        lock_times: locks.to_vec(),
        team_reward: reward,
        terms: usg_sim::world::RewardTerms {
            team_detect: reward,
            ..Default::default()
        },
        uav_separation_pair_steps: 10 * seed,
        ugv_separation_pair_steps: seed,
        steps: 100,
        partial_lock_steps: 10 * seed,
        uav_actions: 600,
        uav_saturated_actions: 60 * seed,
    }
}

#[test]
fn the_summary_averages_lock_times_over_the_episodes_that_reach_them() {
    let sc = Scenario::resolve("1").unwrap();
    let outs = vec![
        outcome(0, &[10.0, 20.0], 1.0),
        outcome(1, &[30.0], 2.0),
        outcome(2, &[], 3.0),
        outcome(3, &[], 6.0),
    ];
    let s = EvalSummary::from_outcomes(&sc, &PolicySpec::Scripted, &PolicySpec::Random, 0, &outs);
    assert_eq!(s.episodes, 4);
    assert_eq!(s.wins, 2);
    assert_eq!(s.win_rate, 0.5);
    assert_eq!(s.lock_counts, [2, 1, 0]);
    assert_eq!(s.lock_times, [Some(20.0), Some(20.0), None]);
    assert_eq!(s.mean_team_reward, 3.0);
    assert_eq!(s.mean_reward_terms["team_detect"], 3.0);
    assert_eq!(s.mean_reward_terms["member_lock"], 0.0);
    assert_eq!(s.mean_uav_separation_violations, 15.0);
    // 0, 10, 20 and 30 of 100 steps with one UGV locked.
    assert!(
        (s.one_lock_fraction - 0.15).abs() < 1e-12,
        "{}",
        s.one_lock_fraction
    );
    // 0, 10, 20 and 30% of the UAV actions saturated.
    let sat = s.uav_saturation.unwrap();
    assert!((sat - 0.15).abs() < 1e-12, "{sat}");
    let (lo, hi) = wilson_interval(2, 4);
    assert_eq!(s.win_ci, [lo, hi]);
    let v: serde_json::Value = serde_json::to_value(&s).unwrap();
    assert!(v["lock_times"][2].is_null());
    assert_eq!(v["win_ci"].as_array().unwrap().len(), 2);
}

#[test]
fn policy_names_parse_and_unknown_ones_say_what_is_allowed() {
    assert_eq!("random".parse::<PolicySpec>().unwrap(), PolicySpec::Random);
    assert_eq!(
        "scripted".parse::<PolicySpec>().unwrap(),
        PolicySpec::Scripted
    );
    let e = "greedy".parse::<PolicySpec>().unwrap_err();
    assert!(e.contains("greedy") && e.contains("random") && e.contains("scripted"));
}

#[test]
fn kaplan_meier_counts_censored_episodes_as_at_risk_until_they_end() {
    use usg_sim::eval::LockSurvival;
    // Censored at 5 s and 40 s; events at 10, 20 and 30 s. By hand: 4 at risk after the
    // censoring at 5 s; S(10) = 3/4, S(20) = 3/4 · 2/3 = 1/2 (the median), S(30) = 1/4.
    // Area to 50 s: 10 · 1 + 10 · 3/4 + 10 · 1/2 + 20 · 1/4 = 27.5.
    let obs = [
        (5.0, false),
        (10.0, true),
        (20.0, true),
        (30.0, true),
        (40.0, false),
    ];
    let s = LockSurvival::of(&obs, 50.0);
    assert_eq!(s.reached, 0.6);
    assert_eq!(s.median, Some(20.0));
    assert!(
        (s.restricted_mean - 27.5).abs() < 1e-12,
        "{}",
        s.restricted_mean
    );
    // Taking the censored episodes as never reaching the lock would put the median at
    // 30 s (the third of five): the censoring is what moves it.
    // Fewer than half reach it: no median; the restricted mean counts the horizon.
    let s = LockSurvival::of(&[(10.0, true), (50.0, false), (50.0, false)], 50.0);
    assert_eq!(s.median, None);
    assert!((s.restricted_mean - (10.0 + 50.0 + 50.0) / 3.0).abs() < 1e-12);
    // Ties: an event and a censoring at the same time, the event first (2 at risk, so
    // S falls to 1/2 and stays there past the last observation): 10 · 1 + 10 · 1/2.
    let s = LockSurvival::of(&[(10.0, true), (10.0, false)], 20.0);
    assert_eq!(s.median, Some(10.0));
    assert!(
        (s.restricted_mean - 15.0).abs() < 1e-12,
        "{}",
        s.restricted_mean
    );
    let s = LockSurvival::of(&[], 20.0);
    assert_eq!((s.reached, s.median, s.restricted_mean), (0.0, None, 20.0));
}

#[test]
fn lock_survival_in_the_summary_uses_every_episode() {
    let sc = Scenario::resolve("1").unwrap();
    let horizon = sc.episode_seconds();
    // Episodes of the scenario's full length: two reach the 1st lock, one the 2nd.
    let full = |seed, locks: &[f64]| EpisodeOutcome {
        steps: sc.episode.steps as u64,
        ..outcome(seed, locks, 0.0)
    };
    let outs = vec![
        full(0, &[10.0, 20.0]),
        full(1, &[30.0]),
        full(2, &[]),
        full(3, &[]),
    ];
    let s = EvalSummary::from_outcomes(&sc, &PolicySpec::Scripted, &PolicySpec::Random, 0, &outs);
    let ls = s.lock_survival.unwrap();
    assert_eq!(ls[0].reached, 0.5);
    assert_eq!(ls[0].median, Some(30.0));
    let want = (10.0 + 30.0 + 2.0 * horizon) / 4.0;
    assert!(
        (ls[0].restricted_mean - want).abs() < 1e-9,
        "{} {want}",
        ls[0].restricted_mean
    );
    assert_eq!(ls[1].median, None);
    assert!((ls[1].restricted_mean - (20.0 + 3.0 * horizon) / 4.0).abs() < 1e-9);
    assert_eq!(ls[2].reached, 0.0);
    assert!((ls[2].restricted_mean - horizon).abs() < 1e-9);
    // Where `lock_times` says 20 s for the 2nd lock (the one episode that reaches it),
    // the restricted mean over all four is near the horizon.
    assert_eq!(s.lock_times[1], Some(20.0));
    let v: serde_json::Value = serde_json::to_value(&s).unwrap();
    assert_eq!(v["lock_survival"][0]["median"], 30.0);
}
