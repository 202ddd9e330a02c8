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

/// Decodes a body of type `T`; `what` names the body in the error (e.g. "step request"), and the
/// field that is wrong where there is one (`options.image_size`).
///
/// An empty payload decodes as an empty map, so requests without arguments may send nothing.
pub fn decode<T: DeserializeOwned>(bytes: &[u8], what: &str) -> Result<T, Error> {
    const EMPTY_MAP: &[u8] = &[0x80];
    let bytes = if bytes.is_empty() { EMPTY_MAP } else { bytes };
    let mut de = rmp_serde::Deserializer::new(bytes);
    let value = T::deserialize(&mut de).map_err(|e| {
        // Decoded again, tracking where it is, only to name the field: no cost when it decodes.
        let mut again = rmp_serde::Deserializer::new(bytes);
        let path = serde_path_to_error::deserialize::<_, T>(&mut again)
            .err()
            .map(|e| e.path().to_string());
        let at = path.filter(|p| p != ".").map(|p| format!(" {p}:")).unwrap_or_default();
        Error::bad_request(format!("invalid {what} body:{at} {}", in_words(&e)))
    })?;
    let consumed = de.get_ref().len();
    if consumed != 0 {
        return Err(Error::bad_request(format!("invalid {what} body: {consumed} trailing bytes")));
    }
    Ok(value)
}

/// A decoding error in words: a value of the wrong type says which type it was (rmp says
/// "wrong msgpack marker FixStr(1)").
fn in_words(e: &rmp_serde::decode::Error) -> String {
    use rmp::Marker::*;
    let rmp_serde::decode::Error::TypeMismatch(marker) = e else { return e.to_string() };
    let kind = match marker {
        FixPos(_) | FixNeg(_) | U8 | U16 | U32 | U64 | I8 | I16 | I32 | I64 => "an integer",
        F32 | F64 => "a float",
        True | False => "a boolean",
        Null => "nil",
        FixStr(_) | Str8 | Str16 | Str32 => "a string",
        Bin8 | Bin16 | Bin32 => "binary data",
        FixArray(_) | Array16 | Array32 => "an array",
        FixMap(_) | Map16 | Map32 => "a map",
        _ => return e.to_string(),
    };
    format!("a value of the wrong type ({kind})")
}

/// Encodes a `batch` reply from each item's encoded reply body (spliced in as it is) or error,
/// so that the outcomes the instances encoded are not decoded and encoded again.
pub fn encode_batch_reply(results: &[Result<Vec<u8>, Error>]) -> Vec<u8> {
    let bodies: usize = results.iter().map(|r| r.as_ref().map_or(64, Vec::len) + 8).sum();
    let mut out = Vec::with_capacity(16 + bodies);
    out.push(0x81); // a map of one entry
    write_short_str(&mut out, "results");
    let n = results.len();
    match n {
        0..=15 => out.push(0x90 | n as u8),
        16..=0xffff => {
            out.push(0xdc);
            out.extend_from_slice(&(n as u16).to_be_bytes());
        }
        _ => {
            out.push(0xdd);
            out.extend_from_slice(&(n as u32).to_be_bytes());
        }
    }
    for result in results {
        out.push(0x81);
        match result {
            Ok(body) => {
                write_short_str(&mut out, "ok");
                out.extend_from_slice(body);
            }
            Err(error) => {
                write_short_str(&mut out, "error");
                out.extend_from_slice(&encode(error));
            }
        }
    }
    out
}

/// A MessagePack fixstr (at most 31 bytes).
fn write_short_str(out: &mut Vec<u8>, s: &str) {
    debug_assert!(s.len() < 32);
    out.push(0xa0 | s.len() as u8);
    out.extend_from_slice(s.as_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Array, ErrorCode, MakeRequest, ResetRequest, StepRequest};

    #[test]
    fn bodies_are_named_maps() {
        let bytes = encode(&MakeRequest {
            task: "xarm/reach".into(),
            options: Default::default(),
            owner: None,
        });
        // fixmap of 2 (task, options), fixstr "task"
        assert_eq!(&bytes[..6], &[0x82, 0xa4, b't', b'a', b's', b'k']);
        let back: MakeRequest = decode(&bytes, "make request").unwrap();
        assert_eq!(back.task, "xarm/reach");
    }

    #[test]
    fn spliced_batch_replies_decode_as_typed_ones() {
        use crate::{
            BatchOutcome, BatchReply, BatchResult, Observation, ResetOutcome, StepOutcome,
        };
        let obs = Observation::single("state", Array::from_f32(vec![1.0, 2.0]));
        let info = crate::Info::from([("is_success".to_owned(), crate::InfoValue::Bool(false))]);
        let step = StepOutcome {
            obs: obs.clone(),
            reward: -0.5,
            terminated: false,
            truncated: true,
            info: info.clone(),
            reset: None,
        };
        let reset = ResetOutcome { obs: obs.clone(), info: info.clone() };
        let error = Error::new(ErrorCode::UnknownEnv, "no env 9");
        for n in [0, 3, 17] {
            let results: Vec<Result<Vec<u8>, Error>> = (0..n)
                .map(|i| match i % 3 {
                    0 => Ok(encode(&step)),
                    1 => Ok(encode(&reset)),
                    _ => Err(error.clone()),
                })
                .collect();
            let bytes = encode_batch_reply(&results);
            let expected = BatchReply {
                results: (0..n)
                    .map(|i| match i % 3 {
                        0 => BatchResult {
                            ok: Some(BatchOutcome {
                                obs: obs.clone(),
                                reward: -0.5,
                                terminated: false,
                                truncated: true,
                                info: info.clone(),
                                reset: None,
                            }),
                            error: None,
                        },
                        1 => BatchResult {
                            ok: Some(BatchOutcome {
                                obs: obs.clone(),
                                reward: 0.0,
                                terminated: false,
                                truncated: false,
                                info: info.clone(),
                                reset: None,
                            }),
                            error: None,
                        },
                        _ => BatchResult { ok: None, error: Some(error.clone()) },
                    })
                    .collect(),
            };
            assert_eq!(decode::<BatchReply>(&bytes, "batch reply").unwrap(), expected, "n = {n}");
        }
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
        let unknown_field =
            encode(&std::collections::BTreeMap::from([("task", "a"), ("colour", "b")]));
        let err = decode::<MakeRequest>(&unknown_field, "make request").unwrap_err();
        assert!(err.message.contains("colour"), "{}", err.message);
        let bad_size = rmpv::Value::Map(vec![
            ("task".into(), "xarm/reach".into()),
            ("options".into(), rmpv::Value::Map(vec![("image_size".into(), (-3).into())])),
        ]);
        let mut bytes = Vec::new();
        rmpv::encode::write_value(&mut bytes, &bad_size).unwrap();
        let err = decode::<MakeRequest>(&bytes, "make request").unwrap_err();
        assert!(
            err.message.starts_with("invalid make request body: options.image_size: invalid value"),
            "the field is named: {}",
            err.message
        );
        let mut trailing = encode(&StepRequest::new(Array::from_f32(vec![0.0; 3])));
        trailing.push(0xc0);
        assert!(decode::<StepRequest>(&trailing, "step request").is_err());
    }
}
