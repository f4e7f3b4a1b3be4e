//! Scenario files: built-ins, defaults, and errors that name the field and range.

use usg_sim::Scenario;
use usg_sim::config::{BUILTIN_SCENARIO_1, ConfigError};

fn err(toml: &str) -> String {
    Scenario::from_toml_str(toml, "test.toml")
        .unwrap_err()
        .to_string()
}

#[test]
fn builtin_scenario_1_holds_table_2_and_equals_the_defaults() {
    let sc = Scenario::resolve("1").unwrap();
    assert_eq!(sc, Scenario::default());
    assert_eq!(sc.episode.dt, 0.1);
    assert_eq!(sc.episode.steps, 1800);
    assert_eq!(
        (sc.uav.count, sc.uav.speed, sc.uav.max_turn_rate),
        (6, 8.6, 3.0)
    );
    assert_eq!(
        (sc.ugv.count, sc.ugv.max_speed, sc.ugv.max_turn_rate),
        (2, 9.2, 1.8)
    );
    assert_eq!((sc.uav.separation, sc.ugv.separation), (32.0, 12.0));
    assert_eq!(sc.lock.radius, 1.6);
    assert_eq!(sc.uav.altitude, 800.0);
    // Every field is written out in the built-in file, not left to the defaults.
    let table: toml::Table = toml::from_str(BUILTIN_SCENARIO_1).unwrap();
    let full: toml::Table = toml::from_str(&toml::to_string(&sc).unwrap()).unwrap();
    for (section, v) in &full {
        if let Some(fields) = v.as_table() {
            for k in fields.keys() {
                assert!(
                    table[section].get(k).is_some(),
                    "1.toml lacks {section}.{k}"
                );
            }
        }
    }
}

#[test]
fn scenario_2_differs_in_the_ugv_side_only() {
    let one = Scenario::resolve("1").unwrap();
    let mut two = Scenario::resolve("2").unwrap();
    assert!(two.ugv.share_sensing);
    assert_eq!(two.ugv.learner, usg_sim::config::UgvLearner::Maddpg);
    two.name = one.name.clone();
    two.ugv.share_sensing = one.ugv.share_sensing;
    two.ugv.learner = one.ugv.learner;
    assert_eq!(one, two);
}

#[test]
fn the_paper_time_presets_differ_from_their_scenario_in_the_arena_only() {
    for k in ["1", "2"] {
        let base = Scenario::resolve(k).unwrap();
        let mut p = Scenario::resolve(&format!("{k}-paper-time")).unwrap();
        assert_eq!((p.arena.width, p.arena.height), (90.0, 90.0));
        assert!(p.validate().is_ok());
        p.name = base.name.clone();
        p.arena = base.arena.clone();
        assert_eq!(p, base, "{k}-paper-time");
    }
}

#[test]
fn a_partial_file_takes_the_rest_from_scenario_1() {
    let sc = Scenario::from_toml_str(
        "[arena]\nwidth = 300.0\nuav_spawn = [0.0, 0.0, 300.0, 30.0]\n",
        "x",
    )
    .unwrap();
    assert_eq!(sc.arena.width, 300.0);
    assert_eq!(sc.uav.speed, 8.6);
}

#[test]
fn out_of_range_values_name_field_value_and_range() {
    let e = err("[uav]\nspeed = -1.0\n");
    assert!(
        e.contains("uav.speed") && e.contains("-1") && e.contains("0 < value ≤ 100 m/s"),
        "{e}"
    );
    let e = err("[lock]\nradius = 0.0\n");
    assert!(e.contains("lock.radius") && e.contains("= 0"), "{e}");
    let e = err("[ugv]\ncount = 0\n");
    assert!(
        e.contains("ugv.count") && e.contains("1 ≤ value ≤ 8"),
        "{e}"
    );
    let e = err("[ugv]\nmin_speed = 10.0\n");
    assert!(
        e.contains("ugv.min_speed") && e.contains("at most ugv.max_speed"),
        "{e}"
    );
    let e = err("[arena]\nugv_spawn = [0.0, 0.0, 500.0, 10.0]\n");
    assert!(
        e.contains("arena.ugv_spawn") && e.contains("inside the arena"),
        "{e}"
    );
    let e = err("[episode]\ndt = nan\n");
    assert!(e.contains("episode.dt"), "{e}");
}

#[test]
fn unknown_fields_and_wrong_types_are_refused() {
    let e = err("[uav]\nsped = 3.0\n");
    assert!(e.contains("sped") && e.contains("test.toml"), "{e}");
    let e = err("[uav]\nspeed = \"fast\"\n");
    assert!(e.contains("speed"), "{e}");
    let e = err("[ugv]\nlearner = \"ppo\"\n");
    assert!(e.contains("ppo"), "{e}");
}

#[test]
fn a_missing_file_is_an_io_error_naming_it() {
    match Scenario::resolve("/nonexistent/scenario.toml") {
        Err(ConfigError::Io { path, .. }) => assert!(path.contains("nonexistent")),
        other => panic!("{other:?}"),
    }
}
