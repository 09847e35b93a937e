//! The independently computed fixtures in ../shared/fixtures (MODEL.md §7).

use isac_uav::channel::{CVec, ChannelField, C64};
use isac_uav::model::{parse_scenario_value, System};
use isac_uav::solver::beam::{arc_optimum, exact_beam, ArcGeometry, ArcOptimum, BeamCoefficients};
use isac_uav::solver::slot::Transmission;
use isac_uav::solver::{metrics, receive};
use serde_json::Value;

fn fixture(name: &str) -> Value {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures").join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).expect("fixture is JSON")
}

fn cvec(v: &Value) -> CVec {
    let items = v.as_array().expect("array of [re, im]");
    CVec::from_iterator(
        items.len(),
        items.iter().map(|z| C64::new(z[0].as_f64().unwrap(), z[1].as_f64().unwrap())),
    )
}

fn nums(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn assert_rel(got: f64, want: f64, tol: f64, what: &str) {
    let scale = want.abs().max(1e-300);
    assert!(
        (got - want).abs() <= tol * scale || (got - want).abs() <= 1e-12,
        "{what}: got {got:.17e}, want {want:.17e} (rel err {:.3e})",
        (got - want).abs() / scale
    );
}

#[test]
fn metrics_los_fixture_matches_to_1e9() {
    let fx = fixture("metrics_los.json");
    let scenario = parse_scenario_value(fx["scenario"].clone()).expect("fixture scenario is valid");
    let sys = System::new(&scenario);
    let field = ChannelField::new(&sys);
    let traj: Vec<[f64; 2]> =
        fx["trajectory_m"].as_array().unwrap().iter().map(|p| [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()]).collect();
    let beams: Vec<CVec> = fx["transmit_beamformers"].as_array().unwrap().iter().map(cvec).collect();
    let exp = &fx["expected"];
    let channels: Vec<_> = traj.iter().enumerate().map(|(s, &q)| field.at(s, q)).collect();
    for (s, ch) in channels.iter().enumerate() {
        for (name, got) in [("h_d", &ch.h_d), ("h_e", &ch.h_e), ("h_r", &ch.h_r)] {
            let want = cvec(&exp[name][s]);
            assert_eq!(got.len(), want.len(), "{name}[{s}] length");
            assert!((got - &want).norm() <= 1e-9 * want.norm(), "{name}[{s}]: {got} vs {want}");
        }
    }
    let receive: Vec<CVec> = channels.iter().map(|ch| receive::mrc(&ch.h_r)).collect();
    let transmit: Vec<Transmission> = beams.iter().cloned().map(Transmission::beam).collect();
    let m = metrics::evaluate(&sys, &channels, &transmit, &receive);
    assert_rel(m.avg_secrecy_rate_bps_hz, exp["avg_secrecy_rate_bps_hz"].as_f64().unwrap(), 1e-9, "avg");
    let p = &m.per_slot;
    let present = |v: &Option<Vec<f64>>| v.clone().expect("one-device metrics carry every per-slot array");
    for (name, got) in [
        ("device_rate_bps_hz", present(&p.device_rate_bps_hz)),
        ("eve_rate_bps_hz", present(&p.eve_rate_bps_hz)),
        ("secrecy_rate_bps_hz", p.secrecy_rate_bps_hz.clone()),
        ("sensing_rate_bps_hz", p.sensing_rate_bps_hz.clone()),
        ("echo_snr_db", present(&p.echo_snr_db)),
        ("tx_power_dbm", present(&p.tx_power_dbm)),
    ] {
        let want = nums(&exp[name]);
        assert_eq!(got.len(), want.len(), "{name} length");
        for (s, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_rel(*g, *w, 1e-9, &format!("{name}[{s}]"));
        }
    }
}

#[test]
fn exact_beam_fixture_values_and_infeasibility() {
    let fx = fixture("exact_beam.json");
    let cases = fx["cases"].as_array().unwrap();
    assert!(cases.len() >= 50);
    let mut feasible_seen = 0;
    for (i, case) in cases.iter().enumerate() {
        let h_d = cvec(&case["h_d"]);
        let h_e = cvec(&case["h_e"]);
        let k = BeamCoefficients {
            a: case["a"].as_f64().unwrap(),
            b: case["b"].as_f64().unwrap(),
            c: case["c"].as_f64().unwrap(),
            power_w: case["power_w"].as_f64().unwrap(),
        };
        let feasible = case["feasible"].as_bool().unwrap();
        let got = exact_beam(&h_d, &h_e, &k);
        match (feasible, got) {
            (false, None) => {}
            (true, Some((w, value))) => {
                feasible_seen += 1;
                let want = case["optimal_value_bps_hz"].as_f64().unwrap();
                assert!((value - want).abs() <= 1e-7 * want.abs().max(1.0), "case {i}: {value} vs {want}");
                // The returned vector realises the value and meets both constraints.
                let dg = h_d.dotc(&w).norm_sqr();
                let eg = h_e.dotc(&w).norm_sqr();
                let realised = (1.0 + k.a * dg).log2() - (1.0 + k.b * eg).log2();
                assert!((realised - value).abs() <= 1e-9 * value.abs().max(1.0), "case {i}: vector gives {realised}");
                assert!(w.norm_squared() <= k.power_w * (1.0 + 1e-9), "case {i}: power");
                assert!(eg >= k.c * (1.0 - 1e-9), "case {i}: sensing {eg} < {}", k.c);
            }
            (f, g) => panic!("case {i}: fixture feasible={f}, solver feasible={}", g.is_some()),
        }
        // The scalar path agrees with the vector path.
        let scalar = arc_optimum(&ArcGeometry::new(&h_d, &h_e), &k);
        assert_eq!(feasible, matches!(scalar, ArcOptimum::Feasible { .. }), "case {i}");
    }
    assert!(feasible_seen > 0);
}
