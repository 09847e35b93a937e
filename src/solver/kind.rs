//! The result's `kind`: which of the two shapes of MODEL.md §6 and §8 a [`super::SolveResult`]
//! has, sent next to the beams it names so that a client can tell them apart by one field
//! (a TypeScript discriminated union narrows on it; checking `schedule` does not).
//!
//! * `"single"`: one device; `transmit_beamformers` is S arrays of Nt `[re, im]`.
//! * `"devices"`: a scenario written with `devices` (even one entry); `transmit_beamformers` is
//!   S arrays of K arrays of Nt `[re, im]`, and `schedule`, `objective` and
//!   `metrics.per_device` are present.
//!
//! The kind is not stored apart from the beams: [`TransmitBeamformers`] serialises as the pair
//! of fields (`#[serde(flatten)]` in `SolveResult`), so the two cannot disagree. A result
//! stored before the field existed has no `kind`; it is read by the beams' nesting depth.

use serde::de::Error as _;
use serde::ser::SerializeStruct;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::TransmitBeamformers;

/// Which shape a result has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResultKind {
    /// One device: one beam per slot.
    Single,
    /// `devices`: one beam per sub-slot, a schedule and per-device metrics.
    Devices,
}

impl ResultKind {
    pub fn as_str(self) -> &'static str {
        match self {
            ResultKind::Single => "single",
            ResultKind::Devices => "devices",
        }
    }
}

impl TransmitBeamformers {
    /// The result's shape.
    pub fn kind(&self) -> ResultKind {
        match self {
            TransmitBeamformers::PerSlot(_) => ResultKind::Single,
            TransmitBeamformers::PerSubSlot(_) => ResultKind::Devices,
        }
    }
}

impl Serialize for TransmitBeamformers {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut s = serializer.serialize_struct("TransmitBeamformers", 2)?;
        s.serialize_field("kind", &self.kind())?;
        match self {
            TransmitBeamformers::PerSlot(b) => s.serialize_field("transmit_beamformers", b)?,
            TransmitBeamformers::PerSubSlot(b) => s.serialize_field("transmit_beamformers", b)?,
        }
        s.end()
    }
}

/// The beams as nested arrays; the nesting depth tells the shape.
#[derive(Deserialize)]
#[serde(untagged)]
enum Beams {
    PerSlot(Vec<Vec<[f64; 2]>>),
    PerSubSlot(Vec<Vec<Vec<[f64; 2]>>>),
}

#[derive(Deserialize)]
struct Wire {
    #[serde(default)]
    kind: Option<ResultKind>,
    transmit_beamformers: Beams,
}

impl<'de> Deserialize<'de> for TransmitBeamformers {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let wire = Wire::deserialize(deserializer)?;
        let beams = match wire.transmit_beamformers {
            Beams::PerSlot(b) => TransmitBeamformers::PerSlot(b),
            Beams::PerSubSlot(b) => TransmitBeamformers::PerSubSlot(b),
        };
        match wire.kind {
            Some(kind) if kind != beams.kind() => Err(D::Error::custom(format!(
                "`kind` is `{}` but `transmit_beamformers` has the shape of `{}`",
                kind.as_str(),
                beams.kind().as_str()
            ))),
            _ => Ok(beams),
        }
    }
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    #[test]
    fn kind_travels_with_the_beams() {
        let single = TransmitBeamformers::PerSlot(vec![vec![[1.0, 0.0], [0.0, 1.0]]]);
        let devices = TransmitBeamformers::PerSubSlot(vec![vec![vec![[1.0, 0.0]], vec![[0.5, 0.5]]]]);
        assert_eq!(
            serde_json::to_value(&single).unwrap(),
            json!({"kind": "single", "transmit_beamformers": [[[1.0, 0.0], [0.0, 1.0]]]})
        );
        assert_eq!(
            serde_json::to_value(&devices).unwrap(),
            json!({"kind": "devices", "transmit_beamformers": [[[[1.0, 0.0]], [[0.5, 0.5]]]]})
        );
        for beams in [single, devices] {
            let back: TransmitBeamformers = serde_json::from_value(serde_json::to_value(&beams).unwrap()).unwrap();
            assert_eq!(back, beams);
        }
    }

    #[test]
    fn a_result_stored_without_kind_is_read_by_its_shape() {
        let old = json!({"transmit_beamformers": [[[[1.0, 0.0]]]]});
        let beams: TransmitBeamformers = serde_json::from_value(old).unwrap();
        assert_eq!(beams.kind(), ResultKind::Devices);
        let old = json!({"transmit_beamformers": [[[1.0, 0.0]]]});
        assert_eq!(serde_json::from_value::<TransmitBeamformers>(old).unwrap().kind(), ResultKind::Single);
    }

    #[test]
    fn a_kind_that_contradicts_the_beams_is_an_error() {
        let bad = json!({"kind": "single", "transmit_beamformers": [[[[1.0, 0.0]]]]});
        let err = serde_json::from_value::<TransmitBeamformers>(bad).unwrap_err().to_string();
        assert!(err.contains("`kind` is `single`") && err.contains("`devices`"), "{err}");
    }
}
