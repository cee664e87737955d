//! Serde for [`nextage::Arm`], which has no serde support of its own:
//! `"right"` or `"left"`.

use nextage::Arm;
use serde::{Deserialize, Deserializer, Serializer};

fn name(arm: Arm) -> &'static str {
    match arm {
        Arm::Right => "right",
        Arm::Left => "left",
    }
}

fn parse<E: serde::de::Error>(s: &str) -> Result<Arm, E> {
    match s.to_ascii_lowercase().as_str() {
        "right" | "rarm" | "r" => Ok(Arm::Right),
        "left" | "larm" | "l" => Ok(Arm::Left),
        _ => Err(E::custom(format!(
            "unknown arm '{s}' (expected \"right\" or \"left\")"
        ))),
    }
}

pub fn serialize<S: Serializer>(arm: &Arm, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(name(*arm))
}

pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Arm, D::Error> {
    let s = String::deserialize(d)?;
    parse(&s)
}

/// The same for `Option<Arm>` (`null` for none).
pub mod option {
    use super::*;

    pub fn serialize<S: Serializer>(arm: &Option<Arm>, s: S) -> Result<S::Ok, S::Error> {
        match arm {
            Some(a) => s.serialize_some(name(*a)),
            None => s.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Arm>, D::Error> {
        match Option::<String>::deserialize(d)? {
            Some(s) => parse(&s).map(Some),
            None => Ok(None),
        }
    }
}
