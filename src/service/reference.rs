//! `docs/reference.md`, the scenario and result reference, rendered from the OpenAPI document
//! ([`super::openapi::document`]): the same schemas, descriptions and preset, so the reference
//! cannot drift from the API. `isac-uav reference` prints it; a test in `tests/it/service.rs`
//! fails when the committed file differs.
//!
//! Columns: the field's path (`[]` marks an array's entries), its JSON type, its unit (from the
//! name's suffix: `_m` metres, `_dbm` dBm, `_bps_hz` bps/Hz, ...), its range (the schema's
//! `minimum`/`maximum`, `minItems`/`maxItems` and `enum`, else the first interval in the
//! description: `[a, b]`, `(a, b]`, `a..=b`), the preset (the expanded paper preset, the
//! document's request example) and the description.

use serde_json::Value;

/// The reference as Markdown (what `isac-uav reference` prints).
pub fn markdown() -> String {
    render(&super::openapi::document())
}

const REF: &str = "#/components/schemas/";

/// One table row.
struct Row {
    path: String,
    cells: Vec<String>,
}

/// A section: a heading, the object's description and its rows.
struct Group {
    path: String,
    description: String,
    rows: Vec<Row>,
}

/// Renders the reference from an OpenAPI document.
pub fn render(doc: &Value) -> String {
    let schemas = &doc["components"]["schemas"];
    let preset = &doc["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["application/json"]["example"];
    let r = Renderer { schemas };
    let mut out = String::new();
    out.push_str(
        "<!-- Generated from the OpenAPI document by `cargo run --release -- reference > docs/reference.md`\n     \
         (src/service/reference.rs); do not edit by hand. tests/it/service.rs checks it is current. -->\n\n",
    );
    out.push_str("# Scenario and result reference\n\n");
    out.push_str(
        "Generated from the schemas of the OpenAPI document (`openapi/openapi.json`, `isac-uav openapi`, \
         `GET /openapi.json`), which the server and the command line share: the same types, descriptions and \
         preset. The model behind the fields is MODEL.md; the HTTP API is [api.md](api.md).\n\n\
         Columns: *unit* follows from the field name's suffix (`_m` m, `_mps` m/s, `_s` s, `_ms` ms, `_dbm` dBm, \
         `_db` dB, `_bps_hz` bps/Hz, `_deg` degrees, `_wavelengths` wavelengths); *range* is the schema's, or the interval its \
         description states; *preset* is the value in the expanded paper preset (`isac-uav preset`, \
         `GET /v1/scenarios/preset`). `[]` in a path marks the entries of an array.\n\n",
    );

    out.push_str("## Scenario\n\n");
    out.push_str(&paragraph(desc(&schemas["ScenarioInput"])));
    out.push_str(" Positions are horizontal `[x, y]` in metres; the UAV flies at `uav.altitude_m`.\n\n");
    let mut groups = Vec::new();
    r.groups("ScenarioInput", "", Some(preset), &mut groups, &mut Seen::default(), true);
    for g in &groups {
        let title = if g.path.is_empty() { "Top level".to_string() } else { format!("`{}`", g.path) };
        out.push_str(&format!("### {title}\n\n"));
        if !g.description.is_empty() && !g.path.is_empty() {
            out.push_str(&paragraph(&g.description));
            out.push_str("\n\n");
        }
        table(&mut out, &["field", "type", "unit", "range", "preset", "description"], &g.rows);
    }

    out.push_str("### The expanded scenario\n\n");
    out.push_str(&r.expanded_section());

    out.push_str("## Result\n\n");
    out.push_str(&paragraph(desc(&schemas["SolveResult"])));
    out.push_str(
        " *present*: `always`; `optional` (omitted when it does not apply); `nullable` (always sent, may be \
         null).\n\n",
    );
    let mut single = Vec::new();
    let mut seen = Seen::default();
    r.groups("SingleDeviceResult", "", None, &mut single, &mut seen, false);
    out.push_str(&format!("### One device (`kind: \"single\"`)\n\n{}\n\n", paragraph(desc(&schemas["SingleDeviceResult"]))));
    let single_rows: Vec<Row> = single.into_iter().flat_map(|g| g.rows).collect();
    table(&mut out, &["field", "type", "unit", "present", "description"], &single_rows);

    let mut multi = Vec::new();
    r.groups("MultiDeviceResult", "", None, &mut multi, &mut seen, false);
    let multi_rows: Vec<Row> = multi.into_iter().flat_map(|g| g.rows).collect();
    let changed: Vec<Row> = multi_rows
        .into_iter()
        .filter(|m| !single_rows.iter().any(|s| s.path == m.path && s.cells == m.cells))
        .collect();
    out.push_str(&format!(
        "### Several devices (`kind: \"devices\"`)\n\n{} The fields below are those that differ from the \
         one-device result or that only it has; every other field is as above.\n\n",
        paragraph(desc(&schemas["MultiDeviceResult"]))
    ));
    table(&mut out, &["field", "type", "unit", "present", "description"], &changed);

    out.push_str("### Enumerations\n\n");
    let mut enums: Vec<(&String, &Value)> =
        schemas.as_object().into_iter().flatten().filter(|(_, s)| s.get("enum").is_some() && s.get("type") == Some(&Value::from("string"))).collect();
    enums.sort_by(|a, b| a.0.cmp(b.0));
    let rows: Vec<Row> = enums
        .into_iter()
        .filter(|(name, _)| r.used_by_reference(name))
        .map(|(name, s)| Row { path: name.clone(), cells: vec![format!("`{name}`"), enum_values(s), cell(desc(s))] })
        .collect();
    table(&mut out, &["schema", "values", "description"], &rows);
    out
}

/// Where the walk is: the schemas being expanded (a cycle guard), and where each result schema
/// was first expanded (later occurrences refer to it: `metrics.nominal` is a `Metrics`, each
/// `metrics.per_device[].per_slot` a `PerSlot`).
#[derive(Default)]
struct Seen {
    stack: Vec<String>,
    first: std::collections::BTreeMap<String, String>,
}

struct Renderer<'a> {
    schemas: &'a Value,
}

impl Renderer<'_> {
    fn schema(&self, name: &str) -> &Value {
        &self.schemas[name]
    }

    /// The object schema a property leads to (through `null`, arrays and `$ref`), with the
    /// path suffix (`[]` per array level), unless it is a pair or an enumeration.
    fn object_of(&self, prop: &Value) -> Option<(String, String)> {
        let s = non_null(prop);
        if let Some(name) = s.get("$ref").and_then(Value::as_str) {
            let name = name.trim_start_matches(REF);
            let target = self.schema(name);
            return target.get("properties").is_some().then(|| (name.to_string(), String::new()));
        }
        if is_type(s, "array") {
            return self.object_of(&s["items"]).map(|(n, suffix)| (n, format!("[]{suffix}")));
        }
        None
    }

    /// Rows for the object schema `name` at `path`, then a group per nested object (input) or
    /// the nested rows in the same list (results).
    fn groups(&self, name: &str, path: &str, preset: Option<&Value>, out: &mut Vec<Group>, seen: &mut Seen, input: bool) {
        let schema = self.schema(name);
        let required: Vec<&str> = schema["required"].as_array().into_iter().flatten().filter_map(Value::as_str).collect();
        let mut rows = Vec::new();
        let mut nested = Vec::new();
        seen.stack.push(name.to_string());
        seen.first.entry(name.to_string()).or_insert_with(|| path.to_string());
        let props = schema["properties"].as_object().cloned().unwrap_or_default();
        let mut keys: Vec<&String> = props.keys().collect();
        if !input {
            keys.sort_by_key(|k| (!required.contains(&k.as_str()), k.to_string()));
        }
        for key in keys {
            let prop = &props[key];
            let full = if path.is_empty() { key.clone() } else { format!("{path}.{key}") };
            let inner = self.object_of(prop);
            let description = self.description(prop);
            let ty = self.type_of(prop);
            let value = preset.and_then(|p| p.get(key));
            if input {
                if let Some((inner_name, suffix)) = &inner {
                    // An object (or an array of objects): a row here, its fields in a group.
                    if !suffix.is_empty() {
                        rows.push(Row {
                            path: full.clone(),
                            cells: vec![code(&full), ty, String::new(), range(prop, &description), preset_cell(value), cell(&description)],
                        });
                    }
                    let child_preset = if suffix.is_empty() { value } else { None };
                    nested.push((inner_name.clone(), format!("{full}{suffix}"), child_preset));
                    continue;
                }
                rows.push(Row {
                    path: full.clone(),
                    cells: vec![code(&full), ty, unit(key), range(prop, &description), preset_cell(value), cell(&description)],
                });
            } else {
                let present = presence(prop, required.contains(&key.as_str()));
                let before = inner.as_ref().and_then(|(n, _)| seen.first.get(n).cloned());
                let text = match &before {
                    Some(at) if *at != format!("{full}{}", inner.as_ref().map(|(_, x)| x.as_str()).unwrap_or_default()) => format!("{description} Its fields are those of `{at}`.").trim().to_string(),
                    _ => description.clone(),
                };
                rows.push(Row { path: full.clone(), cells: vec![code(&full), ty, unit(key), present, cell(&text)] });
                if let (Some((inner_name, suffix)), None) = (inner, before) {
                    let mut sub = Vec::new();
                    self.groups(&inner_name, &format!("{full}{suffix}"), None, &mut sub, seen, false);
                    rows.extend(sub.into_iter().flat_map(|g| g.rows));
                }
            }
        }
        let description = if input { desc(schema).to_string() } else { String::new() };
        out.push(Group { path: path.to_string(), description, rows });
        for (inner_name, inner_path, inner_preset) in nested {
            if !seen.stack.contains(&inner_name) {
                self.groups(&inner_name, &inner_path, inner_preset, out, seen, input);
            }
        }
        seen.stack.pop();
    }

    /// A property's description, else that of the schema it refers to.
    fn description(&self, prop: &Value) -> String {
        if let Some(d) = prop.get("description").and_then(Value::as_str) {
            return d.to_string();
        }
        let s = non_null(prop);
        if let Some(d) = s.get("description").and_then(Value::as_str) {
            return d.to_string();
        }
        if let Some(name) = s.get("$ref").and_then(Value::as_str) {
            return desc(self.schema(name.trim_start_matches(REF))).to_string();
        }
        String::new()
    }

    /// The JSON type, in brief: `number`, `integer (u64)`, `[x, y]`, `"a" \| "b"`, `T[]`,
    /// `object`, `any`.
    fn type_of(&self, prop: &Value) -> String {
        let s = non_null(prop);
        if let Some(name) = s.get("$ref").and_then(Value::as_str) {
            let name = name.trim_start_matches(REF);
            let target = self.schema(name);
            return match name {
                "XyM" => "`[x, y]`".into(),
                "Complex" => "`[re, im]`".into(),
                _ if target.get("enum").is_some() => enum_values(target),
                _ if target.get("properties").is_some() => "object".into(),
                _ if target.get("oneOf").is_some() => {
                    let parts: Vec<String> =
                        target["oneOf"].as_array().into_iter().flatten().map(|v| self.type_of(v)).collect();
                    parts.join(" or ")
                }
                _ => self.type_of(target),
            };
        }
        if let Some(values) = s.get("enum") {
            return enum_values(&serde_json::json!({ "enum": values }));
        }
        if is_type(s, "array") {
            return format!("array of {}", self.type_of(&s["items"]));
        }
        for t in ["number", "boolean", "object"] {
            if is_type(s, t) {
                return t.into();
            }
        }
        if is_type(s, "integer") {
            return match s.get("format").and_then(Value::as_str) {
                Some("uint64") => "integer (u64)".into(),
                _ => "integer".into(),
            };
        }
        if is_type(s, "string") {
            return match s.get("format").and_then(Value::as_str) {
                Some(f) => format!("string ({f})"),
                None => "string".into(),
            };
        }
        "any".into()
    }

    /// The expanded scenario's schemas: what is always present, and the exactly-one pairs.
    fn expanded_section(&self) -> String {
        let mut out = String::from(
            "`isac-uav preset`, `GET /v1/scenarios/preset` and a job record's `scenario` return the expanded scenario \
             (`Scenario`): the same fields with every omitted value filled in from the preset. Every field is present \
             except where the schema says exactly one of two is:\n\n",
        );
        let mut rows = Vec::new();
        for name in super::openapi::EXPANDED {
            let s = self.schema(name);
            let pairs: Vec<String> = s["oneOf"]
                .as_array()
                .into_iter()
                .flatten()
                .filter_map(|v| v["required"][0].as_str().map(code))
                .collect();
            let required: Vec<String> = s["required"].as_array().into_iter().flatten().filter_map(Value::as_str).map(code).collect();
            rows.push(Row {
                path: name.to_string(),
                cells: vec![
                    format!("`{name}`"),
                    required.join(", "),
                    if pairs.is_empty() { "–".into() } else { pairs.join(" or ") },
                ],
            });
        }
        table(&mut out, &["schema", "always present", "exactly one of"], &rows);
        out
    }

    /// Whether an enumeration is reached from the scenario or the result.
    fn used_by_reference(&self, name: &str) -> bool {
        let needle = Value::from(format!("{REF}{name}"));
        let mut seen = Vec::new();
        let mut todo = vec!["ScenarioInput".to_string(), "SingleDeviceResult".to_string(), "MultiDeviceResult".to_string()];
        while let Some(n) = todo.pop() {
            if seen.contains(&n) {
                continue;
            }
            let mut found = false;
            refs(self.schema(&n), &mut |r| {
                if *r == needle {
                    found = true;
                }
                if let Some(s) = r.as_str() {
                    todo.push(s.trim_start_matches(REF).to_string());
                }
            });
            if found {
                return true;
            }
            seen.push(n);
        }
        false
    }
}

/// Calls `f` with every `$ref` value under `v`.
fn refs(v: &Value, f: &mut impl FnMut(&Value)) {
    match v {
        Value::Object(obj) => {
            if let Some(r) = obj.get("$ref") {
                f(r);
            }
            obj.values().for_each(|x| refs(x, f));
        }
        Value::Array(a) => a.iter().for_each(|x| refs(x, f)),
        _ => {}
    }
}

/// The schema without its `null`: `oneOf: [{type: null}, S]` → S; `type: [T, null]` stays
/// (read by [`is_type`]).
fn non_null(s: &Value) -> &Value {
    if let Some(variants) = s.get("oneOf").and_then(Value::as_array) {
        let rest: Vec<&Value> = variants.iter().filter(|v| v.get("type") != Some(&Value::from("null"))).collect();
        if rest.len() == 1 && rest.len() < variants.len() {
            return rest[0];
        }
    }
    s
}

fn nullable(s: &Value) -> bool {
    s["oneOf"].as_array().is_some_and(|vs| vs.iter().any(|v| v.get("type") == Some(&Value::from("null"))))
        || s["type"].as_array().is_some_and(|ts| ts.iter().any(|t| t == "null"))
}

fn is_type(s: &Value, t: &str) -> bool {
    match s.get("type") {
        Some(Value::String(x)) => x == t,
        Some(Value::Array(xs)) => xs.iter().any(|x| x == t),
        _ => false,
    }
}

fn presence(prop: &Value, required: bool) -> String {
    match (required, nullable(prop)) {
        (true, false) => "always",
        (true, true) => "nullable",
        (false, _) => "optional",
    }
    .into()
}

fn desc(s: &Value) -> &str {
    s.get("description").and_then(Value::as_str).unwrap_or_default()
}

/// A description on one line.
fn paragraph(text: &str) -> String {
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// A table cell: one line, `|` escaped.
fn cell(text: &str) -> String {
    paragraph(text).replace('|', "\\|")
}

fn code(text: impl AsRef<str>) -> String {
    format!("`{}`", text.as_ref())
}

fn enum_values(s: &Value) -> String {
    let values: Vec<String> = s["enum"].as_array().into_iter().flatten().map(|v| format!("`{v}`")).collect();
    values.join(", ")
}

/// The unit a field name's suffix stands for.
fn unit(name: &str) -> String {
    const SUFFIXES: [(&str, &str); 9] = [
        ("_bps_hz", "bps/Hz"),
        ("_deg", "deg"),
        ("_wavelengths", "wavelengths"),
        ("_dbm", "dBm"),
        ("_db", "dB"),
        ("_mps", "m/s"),
        ("_ms", "ms"),
        ("_m", "m"),
        ("_s", "s"),
    ];
    SUFFIXES.iter().find(|(suffix, _)| name.ends_with(suffix)).map(|(_, u)| u.to_string()).unwrap_or_default()
}

/// The range: the schema's bounds, else the first interval the description states.
fn range(prop: &Value, description: &str) -> String {
    let s = non_null(prop);
    let bound = |k: &str| s.get(k).map(Value::to_string);
    let mut parts = Vec::new();
    match (bound("minimum"), bound("maximum")) {
        (Some(lo), Some(hi)) => parts.push(format!("{lo}..={hi}")),
        (Some(lo), None) => parts.push(format!("≥ {lo}")),
        (None, Some(hi)) => parts.push(format!("≤ {hi}")),
        (None, None) => {}
    }
    if parts.is_empty() {
        if let Some(r) = interval_in(description) {
            parts.push(r);
        }
    }
    cell(&parts.join(", "))
}

/// The first `[a, b]`, `(a, b]`, `[a, b)`, `(a, b)` with numbers a and b, or `a..=b`, in a text.
fn interval_in(text: &str) -> Option<String> {
    // Text in backticks is code (`[x, y]`, a preset `[60, 30]`), not a range.
    let mut ticks = 0;
    let chars: Vec<char> = text
        .chars()
        .map(|c| {
            if c == '`' {
                ticks += 1;
            }
            if ticks % 2 == 1 || c == '`' {
                '\u{0}'
            } else {
                c
            }
        })
        .collect();
    let text: String = chars.iter().collect();
    let text = text.as_str();
    let number = |from: usize| -> Option<(String, usize)> {
        let mut i = from;
        let mut out = String::new();
        if i < chars.len() && (chars[i] == '-' || chars[i] == '−') {
            out.push('−');
            i += 1;
        }
        let start = i;
        while i < chars.len() && (chars[i].is_ascii_digit() || chars[i] == '.' || chars[i] == 'e' && i > start) {
            out.push(chars[i]);
            i += 1;
        }
        (i > start && chars[start].is_ascii_digit()).then_some((out, i))
    };
    let mut best: Option<(usize, String)> = None;
    for (k, &c) in chars.iter().enumerate() {
        if c == '[' || c == '(' {
            if let Some((a, i)) = number(k + 1) {
                if chars.get(i) == Some(&',') && chars.get(i + 1) == Some(&' ') {
                    if let Some((b, j)) = number(i + 2) {
                        if let Some(&close) = chars.get(j).filter(|&&x| x == ']' || x == ')') {
                            best = Some((k, format!("{c}{a}, {b}{close}")));
                            break;
                        }
                    }
                }
            }
        }
    }
    let dots = text.find("..=").and_then(|at| {
        let before: String = text[..at].chars().rev().take_while(|c| c.is_ascii_digit()).collect::<Vec<_>>().into_iter().rev().collect();
        let after: String = text[at + 3..].chars().take_while(|c| c.is_ascii_digit()).collect();
        (!before.is_empty() && !after.is_empty()).then(|| (text[..at].chars().count() - before.len(), format!("{before}..={after}")))
    });
    match (best, dots) {
        (Some(a), Some(b)) => Some(if a.0 <= b.0 { a.1 } else { b.1 }),
        (a, b) => a.or(b).map(|x| x.1),
    }
}

/// A preset value in brief: whole numbers without `.0`.
fn preset_cell(value: Option<&Value>) -> String {
    fn brief(v: &Value) -> String {
        match v {
            Value::Number(n) => match n.as_f64() {
                Some(x) if n.is_f64() && x.fract() == 0.0 && x.abs() < 1e15 => format!("{}", x as i64),
                _ => n.to_string(),
            },
            Value::Array(a) => format!("[{}]", a.iter().map(brief).collect::<Vec<_>>().join(", ")),
            other => other.to_string(),
        }
    }
    match value {
        None => "–".into(),
        Some(v) => cell(&format!("`{}`", brief(v))),
    }
}

fn table(out: &mut String, header: &[&str], rows: &[Row]) {
    out.push_str(&format!("| {} |\n", header.join(" | ")));
    out.push_str(&format!("|{}\n", "---|".repeat(header.len())));
    for row in rows {
        let cells: Vec<String> = row.cells.iter().map(|c| if c.is_empty() { "–".to_string() } else { c.clone() }).collect();
        out.push_str(&format!("| {} |\n", cells.join(" | ")));
    }
    out.push('\n');
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervals_are_read_from_descriptions() {
        assert_eq!(interval_in("Flight altitude H in m, (0, 10000]. Preset 15."), Some("(0, 10000]".into()));
        assert_eq!(interval_in("Receiver noise power σ² in dBm, [-200, 50]. Preset −80."), Some("[−200, 50]".into()));
        assert_eq!(interval_in("Transmit ULA elements Nt, 1..=256. Preset 16."), Some("1..=256".into()));
        assert_eq!(interval_in("Relative change, (0, 1]. Preset 1e-6."), Some("(0, 1]".into()));
        assert_eq!(interval_in("`[x, y]` in m"), None);
        assert_eq!(interval_in("Horizontal final position in m. Preset `[60, 30]`."), None);
    }

    #[test]
    fn units_follow_the_suffix() {
        assert_eq!(unit("altitude_m"), "m");
        assert_eq!(unit("max_speed_mps"), "m/s");
        assert_eq!(unit("time_limit_s"), "s");
        assert_eq!(unit("solve_ms"), "ms");
        assert_eq!(unit("noise_dbm"), "dBm");
        assert_eq!(unit("rician_k_db"), "dB");
        assert_eq!(unit("objective_bps_hz"), "bps/Hz");
        assert_eq!(unit("max_iterations"), "");
        assert_eq!(unit("tx_antennas"), "");
    }

    #[test]
    fn every_scenario_field_is_in_the_reference() {
        let text = markdown();
        let preset = serde_json::to_value(crate::model::paper_preset()).unwrap();
        fn leaves(v: &Value, path: &str, out: &mut Vec<String>) {
            match v {
                Value::Object(o) => o.iter().for_each(|(k, x)| leaves(x, &if path.is_empty() { k.clone() } else { format!("{path}.{k}") }, out)),
                _ => out.push(path.to_string()),
            }
        }
        let mut paths = Vec::new();
        leaves(&preset, "", &mut paths);
        for path in paths {
            assert!(text.contains(&format!("| `{path}` |")), "{path} missing");
        }
        for path in ["devices[].weight", "eavesdroppers[].uncertainty_m", "metrics.per_slot.secrecy_rate_bps_hz", "convergence[].iteration"] {
            assert!(text.contains(&format!("| `{path}` |")), "{path} missing");
        }
    }
}
