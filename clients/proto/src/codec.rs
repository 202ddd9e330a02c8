//! MessagePack encoding of bodies: maps with named fields, as every language's msgpack reads them.

use crate::error::Error;
use serde::de::DeserializeOwned;
use serde::Serialize;

/// Encodes a body as a MessagePack map with named fields.
pub fn encode<T: Serialize>(body: &T) -> Vec<u8> {
    // Serialising the protocol's own types to a Vec cannot fail: every key is a string and every
    // value a plain MessagePack value.
    rmp_serde::to_vec_named(body).expect("protocol bodies always encode")
}

/// Decodes a body of type `T`; `what` names the body in the error (e.g. "step request").
///
/// An empty payload decodes as an empty map, so requests without arguments may send nothing.
pub fn decode<T: DeserializeOwned>(bytes: &[u8], what: &str) -> Result<T, Error> {
    const EMPTY_MAP: &[u8] = &[0x80];
    let bytes = if bytes.is_empty() { EMPTY_MAP } else { bytes };
    let mut de = rmp_serde::Deserializer::new(bytes);
    let value = T::deserialize(&mut de).map_err(|e| Error::bad_request(format!("invalid {what} body: {e}")))?;
    let consumed = de.get_ref().len();
    if consumed != 0 {
        return Err(Error::bad_request(format!("invalid {what} body: {consumed} trailing bytes")));
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Array, ErrorCode, MakeRequest, ResetRequest, StepRequest};

    #[test]
    fn bodies_are_named_maps() {
        let bytes = encode(&MakeRequest { task: "xarm/reach".into(), options: Default::default() });
        // fixmap of 2 (task, options), fixstr "task"
        assert_eq!(&bytes[..6], &[0x82, 0xa4, b't', b'a', b's', b'k']);
        let back: MakeRequest = decode(&bytes, "make request").unwrap();
        assert_eq!(back.task, "xarm/reach");
    }

    #[test]
    fn empty_payload_is_an_empty_map() {
        let r: ResetRequest = decode(&[], "reset request").unwrap();
        assert_eq!(r.seed, None);
    }

    #[test]
    fn malformed_bodies_are_bad_requests() {
        let cases: &[&[u8]] = &[b"not msgpack at all", &[0xc1], &[0x81, 0xa4, b't']];
        for bytes in cases {
            let err = decode::<StepRequest>(bytes, "step request").unwrap_err();
            assert_eq!(err.code, ErrorCode::BadRequest);
            assert!(err.message.starts_with("invalid step request body"), "{}", err.message);
        }
        let unknown_field = encode(&std::collections::BTreeMap::from([("task", "a"), ("colour", "b")]));
        let err = decode::<MakeRequest>(&unknown_field, "make request").unwrap_err();
        assert!(err.message.contains("colour"), "{}", err.message);
        let mut trailing = encode(&StepRequest { action: Array::from_f32(vec![0.0; 3]) });
        trailing.push(0xc0);
        assert!(decode::<StepRequest>(&trailing, "step request").is_err());
    }
}
