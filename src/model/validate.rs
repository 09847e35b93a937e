//! Parsing and the one validation pass: defaults filled in, every problem collected with its
//! JSON path. After this the solver trusts its input.

use serde::Serialize;

use super::defaults;
use super::scenario::*;

/// One problem with a scenario, located by its JSON path (`uav.tx_antennas`, `device.track_m[3]`).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[cfg_attr(feature = "service", derive(utoipa::ToSchema))]
pub struct FieldError {
    /// Dotted JSON path of the offending field; empty for the document itself.
    #[cfg_attr(feature = "service", schema(example = "uav.tx_antennas"))]
    pub path: String,
    /// What is wrong, with the allowed range.
    #[cfg_attr(feature = "service", schema(example = "must be 1..=256, got 0"))]
    pub message: String,
}

impl std::fmt::Display for FieldError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.path.is_empty() {
            write!(f, "{}", self.message)
        } else {
            write!(f, "{}: {}", self.path, self.message)
        }
    }
}

/// Why a scenario document was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum ScenarioError {
    /// Not JSON at all (HTTP 400).
    Malformed(String),
    /// JSON, but not a scenario: wrong types, unknown fields, or out-of-range values (HTTP 422).
    Invalid(Vec<FieldError>),
}

impl std::fmt::Display for ScenarioError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ScenarioError::Malformed(m) => write!(f, "malformed JSON: {m}"),
            ScenarioError::Invalid(errs) => {
                for (i, e) in errs.iter().enumerate() {
                    if i > 0 {
                        writeln!(f)?;
                    }
                    write!(f, "{e}")?;
                }
                Ok(())
            }
        }
    }
}

impl std::error::Error for ScenarioError {}

/// Parse a scenario document and expand it. Syntax errors are `Malformed`; type errors and
/// unknown fields are `Invalid` with the path of the offending field.
pub fn parse_scenario(text: &str) -> Result<Scenario, ScenarioError> {
    let value: serde_json::Value =
        serde_json::from_str(text).map_err(|e| ScenarioError::Malformed(e.to_string()))?;
    parse_scenario_value(value)
}

/// As [`parse_scenario`], from an already parsed JSON value.
pub fn parse_scenario_value(value: serde_json::Value) -> Result<Scenario, ScenarioError> {
    // serde lets a struct be written as a sequence of its fields; a scenario and its sections
    // are objects only (`[]` is not the preset, `[{}, [7, 0.6]]` is not 7 slots).
    let arrays = arrays_in_place_of_objects(&value);
    if !arrays.is_empty() {
        return Err(ScenarioError::Invalid(arrays));
    }
    let input: ScenarioInput = serde_path_to_error::deserialize(value)
        .map_err(|e| ScenarioError::Invalid(vec![type_error(&e)]))?;
    expand(&input).map_err(ScenarioError::Invalid)
}

/// Every place where an array stands for an object: the document itself, its sections and the
/// entries of its lists. Only known sections are checked here; an unknown field is left to serde,
/// which names it and the fields it could have meant.
fn arrays_in_place_of_objects(value: &serde_json::Value) -> Vec<FieldError> {
    const SECTIONS: [&str; 7] = ["uav", "time", "device", "target", "channel", "sensing", "solver"];
    const LISTS: [&str; 2] = ["devices", "eavesdroppers"];
    match value {
        serde_json::Value::Array(_) => {
            vec![FieldError { path: String::new(), message: "a scenario must be a JSON object, got an array".into() }]
        }
        serde_json::Value::Object(sections) => {
            let mut errors: Vec<FieldError> = sections
                .iter()
                .filter(|(k, v)| v.is_array() && SECTIONS.contains(&k.as_str()))
                .map(|(k, _)| FieldError { path: k.clone(), message: "must be an object, got an array".into() })
                .collect();
            for list_name in LISTS {
                if let Some(serde_json::Value::Array(list)) = sections.get(list_name) {
                    errors.extend(list.iter().enumerate().filter(|(_, v)| v.is_array()).map(|(i, _)| FieldError {
                        path: format!("{list_name}[{i}]"),
                        message: "must be an object, got an array".into(),
                    }));
                }
            }
            errors
        }
        _ => Vec::new(),
    }
}

fn type_error(err: &serde_path_to_error::Error<serde_json::Error>) -> FieldError {
    let path = err.path().to_string();
    let path = if path == "." { String::new() } else { path };
    let inner = err.inner().to_string();
    // serde_json appends " at line L column C"; the path is more useful than the position.
    let inner = match inner.rfind(" at line ") {
        Some(i) => inner[..i].to_string(),
        None => inner,
    };
    let inner = plain_type_names(&inner);
    let message = match unknown_field_hint(&inner) {
        Some(hint) => format!("{inner}; did you mean `{hint}`?"),
        None => inner,
    };
    FieldError { path, message }
}

/// serde names Rust types ("expected i64"); say what a JSON author knows ("an integer").
fn plain_type_names(msg: &str) -> String {
    let Some(i) = msg.rfind("expected ") else { return msg.to_string() };
    let (head, tail) = msg.split_at(i + "expected ".len());
    let word_end = tail.find(|c: char| !c.is_ascii_alphanumeric()).unwrap_or(tail.len());
    let plain = match &tail[..word_end] {
        "i8" | "i16" | "i32" | "i64" | "i128" | "isize" => "an integer",
        "u8" | "u16" | "u32" | "u64" | "u128" | "usize" => "a non-negative integer",
        "f32" | "f64" => "a number",
        _ => return msg.to_string(),
    };
    format!("{head}{plain}{}", &tail[word_end..])
}

/// From serde's "unknown field `x`, expected one of `a`, `b`" pick the closest expected name:
/// a small edit distance (`time.slot` → `slots`), or the only name it abbreviates
/// (`sensing.min_rate` → `min_rate_bps_hz`).
fn unknown_field_hint(msg: &str) -> Option<String> {
    let rest = msg.strip_prefix("unknown field `")?;
    let (given, rest) = rest.split_once('`')?;
    let candidates: Vec<&str> = rest.split('`').skip(1).step_by(2).collect();
    let close = candidates
        .iter()
        .map(|c| (edit_distance(given, c), *c))
        .filter(|(d, c)| *d <= (c.len().max(given.len()) / 3).max(2))
        .min()
        .map(|(_, c)| c.to_string());
    if close.is_some() || given.len() < 3 {
        return close;
    }
    let prefixed: Vec<&str> = candidates.iter().copied().filter(|c| c.starts_with(given)).collect();
    match prefixed.as_slice() {
        [only] => Some(only.to_string()),
        _ => None,
    }
}

fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            let cost = usize::from(ca != *cb);
            cur[j + 1] = (prev[j] + cost).min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

/// Collects problems; each check records at most one error for its path.
struct Checker {
    errors: Vec<FieldError>,
}

impl Checker {
    fn push(&mut self, path: &str, message: String) {
        self.errors.push(FieldError { path: path.to_string(), message });
    }

    /// A finite number in `[lo, hi]` (closed) or `(lo, hi]` when `open_lo`.
    fn real(&mut self, path: &str, value: f64, lo: f64, hi: f64, open_lo: bool) -> f64 {
        let lo_ok = if open_lo { value > lo } else { value >= lo };
        if !value.is_finite() || !lo_ok || value > hi {
            let range = if open_lo { format!("({lo}, {hi}]") } else { format!("[{lo}, {hi}]") };
            self.push(path, format!("must be a finite number in {range}, got {value}"));
        }
        value
    }

    fn int(&mut self, path: &str, value: i64, lo: i64, hi: i64) -> usize {
        if value < lo || value > hi {
            self.push(path, format!("must be {lo}..={hi}, got {value}"));
            return lo.max(0) as usize;
        }
        value as usize
    }

    fn point(&mut self, path: &str, p: Point2) -> Point2 {
        for (i, v) in p.iter().enumerate() {
            if !v.is_finite() || v.abs() > MAX_COORD_M {
                self.push(
                    &format!("{path}[{i}]"),
                    format!("must be a finite coordinate with |x| <= {MAX_COORD_M} m, got {v}"),
                );
            }
        }
        p
    }
}

/// Coordinates beyond this are surely a unit mistake (1000 km).
pub const MAX_COORD_M: f64 = 1.0e6;
pub const MAX_ANTENNAS: i64 = 256;
pub const MAX_SLOTS: i64 = 5000;
/// Devices of one scenario at most (MODEL.md §8).
pub const MAX_DEVICES: usize = 64;
/// Largest device weight: beyond it the weights' ratio, not the rates, decides everything.
pub const MAX_WEIGHT: f64 = 1.0e6;
/// Passive eavesdroppers of one scenario at most (MODEL.md §9).
pub const MAX_EAVESDROPPERS: usize = 16;
/// Largest uncertainty radius, m.
pub const MAX_UNCERTAINTY_M: f64 = 1000.0;

/// Fill in the preset and check every field. Returns all problems at once.
pub fn expand(input: &ScenarioInput) -> Result<Scenario, Vec<FieldError>> {
    let mut ck = Checker { errors: Vec::new() };
    let p = defaults::paper_preset();

    let u = &input.uav;
    let uav = Uav {
        start_m: ck.point("uav.start_m", u.start_m.unwrap_or(p.uav.start_m)),
        end_m: ck.point("uav.end_m", u.end_m.unwrap_or(p.uav.end_m)),
        altitude_m: ck.real("uav.altitude_m", u.altitude_m.unwrap_or(p.uav.altitude_m), 0.0, 1.0e4, true),
        max_speed_mps: ck.real(
            "uav.max_speed_mps",
            u.max_speed_mps.unwrap_or(p.uav.max_speed_mps),
            0.0,
            1.0e3,
            true,
        ),
        tx_antennas: ck.int(
            "uav.tx_antennas",
            u.tx_antennas.unwrap_or(p.uav.tx_antennas as i64),
            1,
            MAX_ANTENNAS,
        ),
        rx_antennas: ck.int(
            "uav.rx_antennas",
            u.rx_antennas.unwrap_or(p.uav.rx_antennas as i64),
            1,
            MAX_ANTENNAS,
        ),
        antenna_spacing_wavelengths: ck.real(
            "uav.antenna_spacing_wavelengths",
            u.antenna_spacing_wavelengths.unwrap_or(p.uav.antenna_spacing_wavelengths),
            0.0,
            10.0,
            true,
        ),
        tx_power_dbm: ck.real(
            "uav.tx_power_dbm",
            u.tx_power_dbm.unwrap_or(p.uav.tx_power_dbm),
            -100.0,
            100.0,
            false,
        ),
        sensing_stream: u.sensing_stream.unwrap_or(p.uav.sensing_stream),
    };

    let t = &input.time;
    let time = Time {
        slots: ck.int("time.slots", t.slots.unwrap_or(p.time.slots as i64), 1, MAX_SLOTS),
        slot_duration_s: ck.real(
            "time.slot_duration_s",
            t.slot_duration_s.unwrap_or(p.time.slot_duration_s),
            0.0,
            3600.0,
            true,
        ),
    };
    let slots_ok = !ck.errors.iter().any(|e| e.path == "time.slots");

    let preset_device = p.device.clone().expect("the preset has one device");
    if input.device.is_some() && input.devices.is_some() {
        ck.push("devices", "give at most one of `device` and `devices`".to_string());
    }
    let (device, devices) = match (&input.device, &input.devices) {
        // Both given: the error is recorded; the list is still checked so every problem shows.
        (_, Some(list)) => {
            if list.is_empty() || list.len() > MAX_DEVICES {
                ck.push("devices", format!("must have 1..={MAX_DEVICES} devices, got {}", list.len()));
            }
            let expanded = list
                .iter()
                .enumerate()
                .map(|(i, d)| {
                    let path = format!("devices[{i}]");
                    let as_node = NodeInput { position_m: d.position_m, track_m: d.track_m.clone(), noise_dbm: d.noise_dbm, rician_k_db: d.rician_k_db };
                    let n = node(&mut ck, &path, &as_node, &preset_device, time.slots, slots_ok);
                    let weight = d.weight.unwrap_or(1.0);
                    if !weight.is_finite() || weight <= 0.0 || weight > MAX_WEIGHT {
                        ck.push(&format!("{path}.weight"), format!("must be a finite number in (0, {MAX_WEIGHT}], got {weight}"));
                    }
                    Device { position_m: n.position_m, track_m: n.track_m, noise_dbm: n.noise_dbm, rician_k_db: n.rician_k_db, weight }
                })
                .collect();
            (None, Some(expanded))
        }
        (given, None) => {
            let input = given.clone().unwrap_or_default();
            (Some(node(&mut ck, "device", &input, &preset_device, time.slots, slots_ok)), None)
        }
    };
    let objective = input.objective.unwrap_or(p.objective);
    let target = listener(&mut ck, "target", &input.target, Some(&p.target), time.slots, slots_ok);
    let eavesdroppers: Vec<Target> = match &input.eavesdroppers {
        None => Vec::new(),
        Some(list) => {
            if list.len() > MAX_EAVESDROPPERS {
                ck.push("eavesdroppers", format!("must have at most {MAX_EAVESDROPPERS} entries, got {}", list.len()));
            }
            list.iter()
                .enumerate()
                .map(|(i, e)| listener(&mut ck, &format!("eavesdroppers[{i}]"), e, None, time.slots, slots_ok))
                .collect()
        }
    };

    let c = &input.channel;
    let channel = Channel {
        model: c.model.unwrap_or(p.channel.model),
        ref_path_loss_db: ck.real(
            "channel.ref_path_loss_db",
            c.ref_path_loss_db.unwrap_or(p.channel.ref_path_loss_db),
            -200.0,
            0.0,
            false,
        ),
        path_loss_exponent: ck.real(
            "channel.path_loss_exponent",
            c.path_loss_exponent.unwrap_or(p.channel.path_loss_exponent),
            1.0,
            10.0,
            false,
        ),
        seed: c.seed.unwrap_or(p.channel.seed),
    };

    let s = &input.sensing;
    let given = [("min_rate_bps_hz", s.min_rate_bps_hz.is_some()), ("min_snr_db", s.min_snr_db.is_some()), ("max_angle_crb_deg", s.max_angle_crb_deg.is_some())];
    let named: Vec<String> = given.iter().filter(|g| g.1).map(|g| format!("`{}`", g.0)).collect();
    if named.len() > 1 {
        ck.push("sensing", format!("give at most one of `min_rate_bps_hz`, `min_snr_db` and `max_angle_crb_deg`, got {}", named.join(" and ")));
    }
    let (min_rate_bps_hz, min_snr_db, max_angle_crb_deg) = match (s.min_rate_bps_hz, s.min_snr_db, s.max_angle_crb_deg) {
        (None, None, None) => (p.sensing.min_rate_bps_hz, p.sensing.min_snr_db, p.sensing.max_angle_crb_deg),
        (rate, snr, crb) => (
            rate.map(|r| ck.real("sensing.min_rate_bps_hz", r, 0.0, 100.0, false)),
            snr.filter(|_| rate.is_none()).map(|db| ck.real("sensing.min_snr_db", db, -100.0, 300.0, false)),
            crb.filter(|_| rate.is_none() && snr.is_none()).map(|deg| ck.real("sensing.max_angle_crb_deg", deg, 0.0, 90.0, true)),
        ),
    };
    let snapshots = ck.int("sensing.snapshots", s.snapshots.map_or(i64::from(p.sensing.snapshots), i64::from), 1, 1_000_000) as u32;
    let sensing = Sensing {
        min_rate_bps_hz,
        min_snr_db,
        max_angle_crb_deg,
        snapshots,
        path_loss_exponent: ck.real(
            "sensing.path_loss_exponent",
            s.path_loss_exponent.unwrap_or(p.sensing.path_loss_exponent),
            0.5,
            10.0,
            false,
        ),
        reflection_gain_db: ck.real(
            "sensing.reflection_gain_db",
            s.reflection_gain_db.unwrap_or(p.sensing.reflection_gain_db),
            -100.0,
            100.0,
            false,
        ),
        noise_dbm: ck.real(
            "sensing.noise_dbm",
            s.noise_dbm.unwrap_or(p.sensing.noise_dbm),
            -250.0,
            50.0,
            false,
        ),
    };

    let v = &input.solver;
    let solver = SolverConfig {
        algorithm: v.algorithm.unwrap_or(p.solver.algorithm),
        beamforming: v.beamforming.unwrap_or(p.solver.beamforming),
        max_iterations: ck.int(
            "solver.max_iterations",
            v.max_iterations.unwrap_or(p.solver.max_iterations as i64),
            1,
            100_000,
        ),
        tolerance: ck.real("solver.tolerance", v.tolerance.unwrap_or(p.solver.tolerance), 0.0, 1.0, true),
        time_limit_s: ck.real(
            "solver.time_limit_s",
            v.time_limit_s.unwrap_or(p.solver.time_limit_s),
            0.0,
            86_400.0,
            true,
        ),
        upper_bound: v.upper_bound.unwrap_or(p.solver.upper_bound),
    };
    // MODEL.md §10: `mrt` and the SCA beam step are the paper's single-stream baselines; the
    // comparison a client wants is the same scenario without the stream.
    if uav.sensing_stream {
        if solver.algorithm == Algorithm::Mrt {
            ck.push(
                "solver.algorithm",
                "must not be \"mrt\" with uav.sensing_stream true: it is a single-stream baseline (compare with the same scenario and sensing_stream false)".to_string(),
            );
        }
        if solver.beamforming == Beamforming::Sca {
            ck.push(
                "solver.beamforming",
                "must not be \"sca\" with uav.sensing_stream true: the paper's SCA step has one stream (use \"exact\")".to_string(),
            );
        }
    }
    // MODEL.md §11. With one receive antenna the echo carries no angle (Q = 0). Fact 16 makes the
    // CRB a sensing threshold on the LoS beam gain. Under Rician channels that is not the leak's
    // gain: the nominal beam step has three vectors (solver::split_beam), §9's exchange takes
    // the LoS links as its sensing points (solver::robust), and with the stream fact 14's
    // program takes the LMI beside the Rician leak.
    if sensing.max_angle_crb_deg.is_some() && uav.rx_antennas < 2 {
        ck.push("sensing.max_angle_crb_deg", format!("needs uav.rx_antennas >= 2 (one antenna cannot estimate an angle), got {}", uav.rx_antennas));
    }

    if ck.errors.is_empty() {
        Ok(Scenario { uav, time, device, devices, objective, target, eavesdroppers, channel, sensing, solver })
    } else {
        Err(ck.errors)
    }
}

fn node(
    ck: &mut Checker,
    name: &str,
    input: &NodeInput,
    preset: &Node,
    slots: usize,
    slots_ok: bool,
) -> Node {
    let (position_m, track_m) = match (&input.position_m, &input.track_m) {
        (Some(_), Some(_)) => {
            ck.push(name, "give at most one of `position_m` and `track_m`".to_string());
            (input.position_m, None)
        }
        (Some(p), None) => (Some(ck.point(&format!("{name}.position_m"), *p)), None),
        (None, Some(track)) => {
            if slots_ok && track.len() != slots {
                ck.push(
                    &format!("{name}.track_m"),
                    format!("must have exactly time.slots = {slots} points, got {}", track.len()),
                );
            }
            for (i, p) in track.iter().enumerate() {
                ck.point(&format!("{name}.track_m[{i}]"), *p);
            }
            (None, Some(track.clone()))
        }
        (None, None) => (preset.position_m, preset.track_m.clone()),
    };
    Node {
        position_m,
        track_m,
        noise_dbm: ck.real(
            &format!("{name}.noise_dbm"),
            input.noise_dbm.unwrap_or(preset.noise_dbm),
            -200.0,
            50.0,
            false,
        ),
        rician_k_db: ck.real(
            &format!("{name}.rician_k_db"),
            input.rician_k_db.unwrap_or(preset.rician_k_db),
            -100.0,
            100.0,
            false,
        ),
    }
}

/// The target (`preset` given: an omitted position takes it) or an eavesdropper (no preset: it
/// must give exactly one of `position_m` and `track_m`), with its uncertainty radius.
fn listener(ck: &mut Checker, name: &str, input: &TargetInput, preset: Option<&Target>, slots: usize, slots_ok: bool) -> Target {
    let defaults = Target { position_m: None, track_m: None, noise_dbm: -80.0, rician_k_db: 5.0, uncertainty_m: 0.0 };
    let preset = preset.unwrap_or(&defaults);
    if preset.position_m.is_none() && preset.track_m.is_none() && (input.position_m.is_some() == input.track_m.is_some()) {
        ck.push(name, "give exactly one of position_m and track_m".to_string());
    }
    let as_node = NodeInput { position_m: input.position_m, track_m: input.track_m.clone(), noise_dbm: input.noise_dbm, rician_k_db: input.rician_k_db };
    // The exactly-one error above already covers "both given".
    let as_node = if preset.position_m.is_none() && as_node.position_m.is_some() && as_node.track_m.is_some() {
        NodeInput { track_m: None, ..as_node }
    } else {
        as_node
    };
    let n = node(ck, name, &as_node, &preset.node(), slots, slots_ok);
    let uncertainty_m = ck.real(
        &format!("{name}.uncertainty_m"),
        input.uncertainty_m.unwrap_or(preset.uncertainty_m),
        0.0,
        MAX_UNCERTAINTY_M,
        false,
    );
    Target { position_m: n.position_m, track_m: n.track_m, noise_dbm: n.noise_dbm, rician_k_db: n.rician_k_db, uncertainty_m }
}

impl Scenario {
    /// Re-validate an expanded scenario (e.g. one deserialised directly as [`Scenario`]).
    pub fn validate(&self) -> Result<(), Vec<FieldError>> {
        expand(&self.to_input()).map(|_| ())
    }

    /// The same scenario in input form (all fields explicit).
    pub fn to_input(&self) -> ScenarioInput {
        let value = serde_json::to_value(self).expect("scenario serialises");
        serde_json::from_value(value).expect("expanded scenario is a valid input document")
    }
}
