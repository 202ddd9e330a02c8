//! Unguessable identifiers: env handles and client keys, 128 random bits each, written as 32
//! lowercase hex digits (in keys and messages alike).

use crate::error::Error;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use std::str::FromStr;

/// 128 bits from the operating system's generator.
pub(crate) fn random_bits() -> u128 {
    let mut bytes = [0u8; 16];
    getrandom::fill(&mut bytes).expect("the operating system's random generator works");
    u128::from_le_bytes(bytes)
}

/// Parses exactly 32 lowercase hex digits.
fn parse_hex(text: &str, what: &str) -> Result<u128, Error> {
    let valid = text.len() == 32 && text.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'));
    match valid {
        true => Ok(u128::from_str_radix(text, 16).expect("32 hex digits")),
        false => Err(Error::bad_request(format!("{what} {text:?} is not 32 lowercase hex digits"))),
    }
}

/// The handle of an env instance: a capability, valid only for the client that made it and only
/// on the server run that made it.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct EnvId(u128);

impl EnvId {
    pub fn random() -> Self {
        Self(random_bits())
    }
}

impl fmt::Display for EnvId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:032x}", self.0)
    }
}

impl fmt::Debug for EnvId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "EnvId({self})")
    }
}

impl FromStr for EnvId {
    type Err = Error;
    fn from_str(text: &str) -> Result<Self, Error> {
        parse_hex(text, "env id").map(Self)
    }
}

/// A client's secret: sent with each of its requests (in the zenoh attachment, see
/// [`crate::Caller`]), never in a key or a log; the envs a client makes answer only to its key.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ClientKey(u128);

impl ClientKey {
    pub fn random() -> Self {
        Self(random_bits())
    }

    /// Compares in time independent of where the keys differ.
    pub fn matches(&self, other: &ClientKey) -> bool {
        (self.0 ^ other.0).count_ones() == 0
    }
}

impl fmt::Debug for ClientKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("ClientKey(<secret>)")
    }
}

impl FromStr for ClientKey {
    type Err = Error;
    fn from_str(text: &str) -> Result<Self, Error> {
        parse_hex(text, "client key").map(Self)
    }
}

macro_rules! hex_serde {
    ($type:ty, $what:literal) => {
        impl Serialize for $type {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(&format!("{:032x}", self.0))
            }
        }

        impl<'de> Deserialize<'de> for $type {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let text = String::deserialize(d)?;
                parse_hex(&text, $what).map(Self).map_err(|e| serde::de::Error::custom(e.message))
            }
        }
    };
}

hex_serde!(EnvId, "env id");
hex_serde!(ClientKey, "client key");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_random_and_round_trip() {
        let (a, b) = (EnvId::random(), EnvId::random());
        assert_ne!(a, b);
        assert_eq!(a.to_string().len(), 32);
        assert_eq!(a.to_string().parse::<EnvId>().unwrap(), a);
        let bytes = crate::encode(&a);
        assert_eq!(crate::decode::<EnvId>(&bytes, "id").unwrap(), a);
        for bad in ["7", "ABCDEF00000000000000000000000000", "0000000000000000000000000000000g"] {
            assert!(bad.parse::<EnvId>().unwrap_err().message.contains("32 lowercase hex"));
        }
        let key = ClientKey::random();
        assert!(!format!("{key:?}").contains(&format!("{:032x}", key.0)));
        assert!(key.matches(&key) && !key.matches(&ClientKey::random()));
    }
}
