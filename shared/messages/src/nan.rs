//! JSON has no NaN: serde_json writes it as `null`; these read `null` back as NaN.

use serde::{Deserialize, Deserializer};

pub(crate) fn f64<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

pub(crate) fn array<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; crate::MAX_LEGS], D::Error> {
    let v = <[Option<f64>; crate::MAX_LEGS]>::deserialize(d)?;
    Ok(v.map(|x| x.unwrap_or(f64::NAN)))
}

pub(crate) fn array4<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 4], D::Error> {
    let v = <[Option<f64>; 4]>::deserialize(d)?;
    Ok(v.map(|x| x.unwrap_or(f64::NAN)))
}
