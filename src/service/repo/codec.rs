//! How both drivers store a result: compressed on the replica, so a finish writes (and on
//! PostgreSQL sends) a few pages instead of dozens.
//!
//! An encoded result is a tag byte ([`RESULT_LZ4`]), the JSON's length in bytes (u32,
//! little-endian), then the JSON as one LZ4 block. Results are most of what a job writes, and
//! they repeat themselves (a hovering UAV's slots share their beams): the ~5 ms LoS job's 24 KB
//! become 3.7 KB, the 300-slot one's 350 KB become 5 KB. Results stored before as plain JSON
//! text are still read.
//!
//! Every stored form is checked when it is read ([`read_result`]): a block must decode, and
//! what it or a text value holds must be what the store wrote, a JSON document whose top level
//! is an object (a result). Anything else (a bare text value, a number, an array, truncated
//! JSON) is [`StoreError::Corrupt`] (a 500 `store-integrity`), never served as a result.

use super::StoreError;

/// The tag of an LZ4-block result.
pub const RESULT_LZ4: u8 = 1;

/// The most a stored result may claim to expand to: a guard against a corrupt length.
const MAX_RESULT_BYTES: usize = 1 << 30;

/// The encoded result, or None for one longer than [`decode_result`] accepts (stored as text).
pub fn encode_result(json: &str) -> Option<Vec<u8>> {
    if json.len() > MAX_RESULT_BYTES {
        return None;
    }
    let len = u32::try_from(json.len()).ok()?;
    let block = lz4_flex::block::compress(json.as_bytes());
    let mut out = Vec::with_capacity(5 + block.len());
    out.push(RESULT_LZ4);
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(&block);
    Some(out)
}

/// The JSON of a stored result, checked: `text` (a result stored before as plain JSON) or
/// `encoded` (an LZ4 block); None when there is neither.
pub fn read_result(store: &'static str, text: Option<String>, encoded: Option<Vec<u8>>) -> Result<Option<String>, StoreError> {
    let json = match (text, encoded) {
        (_, Some(bytes)) => decode_result(store, &bytes)?,
        (Some(text), None) => text,
        (None, None) => return Ok(None),
    };
    check_result(store, &json)?;
    Ok(Some(json))
}

/// Whether `json` is what the store writes for a result: one well-formed JSON object (serde
/// reads the whole document; its members are skipped, not built).
pub fn check_result(store: &'static str, json: &str) -> Result<(), StoreError> {
    serde_json::from_str::<std::collections::BTreeMap<String, serde::de::IgnoredAny>>(json)
        .map(|_| ())
        .map_err(|e| StoreError::Corrupt { store, detail: format!("a stored result is not a result (a JSON object): {e}") })
}

/// The JSON of an encoded result; what is wrong with it, as [`StoreError::Corrupt`], otherwise.
pub fn decode_result(store: &'static str, bytes: &[u8]) -> Result<String, StoreError> {
    let corrupt = |detail: String| StoreError::Corrupt { store, detail };
    let (tag, len, block) = match bytes {
        [tag, a, b, c, d, block @ ..] => (*tag, u32::from_le_bytes([*a, *b, *c, *d]) as usize, block),
        _ => return Err(corrupt(format!("a stored result of {} bytes is too short", bytes.len()))),
    };
    if tag != RESULT_LZ4 {
        return Err(corrupt(format!("a stored result has unknown encoding {tag}")));
    }
    if len > MAX_RESULT_BYTES {
        return Err(corrupt(format!("a stored result claims {len} bytes")));
    }
    let json = lz4_flex::block::decompress(block, len).map_err(|e| corrupt(format!("a stored result does not decompress: {e}")))?;
    if json.len() != len {
        return Err(corrupt(format!("a stored result expands to {} bytes, not {len}", json.len())));
    }
    String::from_utf8(json).map_err(|_| corrupt("a stored result is not UTF-8".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A result reads back byte for byte; one that does not decode is an error naming what is
    /// wrong, never a panic or a huge allocation.
    #[test]
    fn results_round_trip_and_corrupt_ones_are_reported() {
        for json in ["", r#"{"ok":[1,2,3,1,2,3,1,2,3]}"#, "Übertragung α, Übertragung α, Übertragung α"] {
            assert_eq!(decode_result("test", &encode_result(json).unwrap()).unwrap(), json);
        }
        let good = encode_result(r#"{"ok":[1,2,3,1,2,3,1,2,3]}"#).unwrap();
        let mut wrong_tag = good.clone();
        wrong_tag[0] = 9;
        let mut huge = good.clone();
        huge[1..5].copy_from_slice(&u32::MAX.to_le_bytes());
        let mut longer = good.clone();
        longer[1..5].copy_from_slice(&((good.len() as u32) * 4).to_le_bytes());
        let mut garbled = good.clone();
        garbled.truncate(8);
        let cases = [
            ("too short", vec![RESULT_LZ4, 1, 0]),
            ("unknown encoding", wrong_tag),
            ("claims", huge),
            ("expands to", longer),
            ("", garbled),
        ];
        for (what, bytes) in cases {
            match decode_result("test", &bytes) {
                Err(StoreError::Corrupt { detail, .. }) => assert!(detail.contains(what), "{detail} (for {bytes:?})"),
                other => panic!("{bytes:?} decoded as {other:?}"),
            }
        }
    }

    /// A text value or a block that is not a result (issue 30: a text value was served as the
    /// result) is an integrity error; a result, stored either way, reads.
    #[test]
    fn every_stored_form_is_checked() {
        let result = r#"{"algorithm":"joint","status":"converged","objective_bps_hz":1.0}"#;
        assert_eq!(read_result("test", Some(result.into()), None).unwrap().as_deref(), Some(result));
        assert_eq!(read_result("test", None, encode_result(result)).unwrap().as_deref(), Some(result));
        assert_eq!(read_result("test", None, None).unwrap(), None);
        for bad in ["not a result", "", "null", "42", r#""text""#, "[1,2]", r#"{"status":"x","algorithm":"y""#, r#"{"a":1} trailing"#] {
            for stored in [(Some(bad.to_string()), None), (None, encode_result(bad))] {
                match read_result("test", stored.0.clone(), stored.1.clone()) {
                    Err(StoreError::Corrupt { detail, .. }) => assert!(detail.contains("not a result"), "{detail}"),
                    other => panic!("{bad:?} read as {other:?}"),
                }
            }
        }
    }
}
