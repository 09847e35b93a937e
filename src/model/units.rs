//! Unit conversions. Powers in the solver are in watts, gains linear.

/// dBm → W.
pub fn dbm_to_w(dbm: f64) -> f64 {
    10f64.powf((dbm - 30.0) / 10.0)
}

/// W → dBm; `-inf` for zero power.
pub fn w_to_dbm(w: f64) -> f64 {
    10.0 * w.log10() + 30.0
}

/// dB → linear power ratio.
pub fn db_to_lin(db: f64) -> f64 {
    10f64.powf(db / 10.0)
}

/// Linear power ratio → dB.
pub fn lin_to_db(x: f64) -> f64 {
    10.0 * x.log10()
}

/// OpenAPI shapes of the JSON pairs, for `#[schema(value_type = ...)]`: a `[f64; 2]` alone is
/// documented as an array of any length, so generated clients cannot type it as a pair.
/// `prefixItems` gives TypeScript generators a tuple and `minItems`/`maxItems` = 2 every
/// validator the length. With `items: {type: number}` beside the two `prefixItems` one generator
/// read a third element, so the pair is closed: `items: false` here (JSON Schema 2020-12), which
/// `service::openapi::document` then leaves out of the document, because openapi-python-client
/// refuses a boolean schema; `maxItems: 2` closes the tuple there.
#[cfg(feature = "service")]
pub mod schema {
    use std::borrow::Cow;

    use utoipa::openapi::schema::{ArrayBuilder, ArrayItems, ObjectBuilder, Schema, SchemaType, Type};
    use utoipa::openapi::RefOr;

    fn pair(first: &str, second: &str, description: &str) -> RefOr<Schema> {
        let number = |d: &str| ObjectBuilder::new().schema_type(SchemaType::Type(Type::Number)).description(Some(d)).build();
        ArrayBuilder::new()
            .items(ArrayItems::False)
            .prefix_items([number(first), number(second)])
            .min_items(Some(2))
            .max_items(Some(2))
            .description(Some(description))
            .into()
    }

    /// A horizontal position `[x, y]`, m.
    pub struct XyM;

    impl utoipa::PartialSchema for XyM {
        fn schema() -> RefOr<Schema> {
            pair("x, m", "y, m", "A horizontal position `[x, y]` in metres.")
        }
    }

    impl utoipa::ToSchema for XyM {
        fn name() -> Cow<'static, str> {
            Cow::Borrowed("XyM")
        }
    }

    /// A complex number `[re, im]`.
    pub struct Complex;

    impl utoipa::PartialSchema for Complex {
        fn schema() -> RefOr<Schema> {
            pair("real part", "imaginary part", "A complex number `[re, im]`.")
        }
    }

    impl utoipa::ToSchema for Complex {
        fn name() -> Cow<'static, str> {
            Cow::Borrowed("Complex")
        }
    }
}
