//! Scenario parsing and validation: defaults, every error listed with its JSON path.

use isac_uav::model::{paper_preset, parse_scenario, ScenarioError};

use crate::helpers::scenario_errors as errors;

#[test]
fn empty_object_is_the_paper_preset() {
    assert_eq!(parse_scenario("{}").unwrap(), paper_preset());
}

#[test]
fn expanded_preset_round_trips_as_input() {
    let text = serde_json::to_string(&paper_preset()).unwrap();
    assert_eq!(parse_scenario(&text).unwrap(), paper_preset());
}

#[test]
fn every_problem_is_listed_with_its_path() {
    let errs = errors(
        r#"{"uav":{"tx_antennas":0,"altitude_m":-3,"rx_antennas":300},
            "time":{"slots":3,"slot_duration_s":0},
            "device":{"track_m":[[0,0],[1,1]]},
            "target":{"position_m":[1,2],"track_m":[[0,0],[1,1],[2,2]]},
            "sensing":{"min_rate_bps_hz":5,"min_snr_db":10},
            "solver":{"tolerance":0,"max_iterations":0}}"#,
    );
    let paths: Vec<&str> = errs.iter().map(|e| e.path.as_str()).collect();
    for want in [
        "uav.tx_antennas",
        "uav.altitude_m",
        "uav.rx_antennas",
        "time.slot_duration_s",
        "device.track_m",
        "target",
        "sensing",
        "solver.tolerance",
        "solver.max_iterations",
    ] {
        assert!(paths.contains(&want), "missing {want} in {paths:?}");
    }
    let tx = errs.iter().find(|e| e.path == "uav.tx_antennas").unwrap();
    assert_eq!(tx.to_string(), "uav.tx_antennas: must be 1..=256, got 0");
    let track = errs.iter().find(|e| e.path == "device.track_m").unwrap();
    assert!(track.message.contains("exactly time.slots = 3"), "{}", track.message);
}

#[test]
fn unknown_fields_are_errors_with_a_hint() {
    let errs = errors(r#"{"uav":{"tx_antenas":4}}"#);
    assert_eq!(errs.len(), 1);
    assert!(errs[0].path.starts_with("uav"), "{:?}", errs[0]);
    assert!(errs[0].message.contains("unknown field `tx_antenas`"), "{}", errs[0].message);
    assert!(errs[0].message.contains("did you mean `tx_antennas`"), "{}", errs[0].message);
    let top = errors(r#"{"uavs":{}}"#);
    assert!(top[0].message.contains("did you mean `uav`"), "{}", top[0].message);
}

#[test]
fn wrong_types_name_the_field() {
    let errs = errors(r#"{"time":{"slots":"many"}}"#);
    assert_eq!(errs[0].path, "time.slots");
    let errs = errors(r#"{"device":{"position_m":[1]}}"#);
    assert_eq!(errs[0].path, "device.position_m");
    let errs = errors(r#"{"channel":{"model":"awgn"}}"#);
    assert_eq!(errs[0].path, "channel.model");
}

#[test]
fn malformed_json_is_not_a_validation_error() {
    assert!(matches!(parse_scenario("{\"uav\":"), Err(ScenarioError::Malformed(_))));
    // JSON has no NaN/Infinity literals, and overflowing numbers are rejected by the parser.
    assert!(parse_scenario(r#"{"uav":{"altitude_m":NaN}}"#).is_err());
    assert!(parse_scenario(r#"{"uav":{"altitude_m":1e400}}"#).is_err());
}

#[test]
fn coordinates_and_track_points_are_checked_individually() {
    let errs = errors(r#"{"time":{"slots":2},"target":{"track_m":[[0,0],[1e9,0]]},"uav":{"end_m":[0,-1e7]}}"#);
    let paths: Vec<&str> = errs.iter().map(|e| e.path.as_str()).collect();
    assert!(paths.contains(&"target.track_m[1][0]"), "{paths:?}");
    assert!(paths.contains(&"uav.end_m[1]"), "{paths:?}");
}
