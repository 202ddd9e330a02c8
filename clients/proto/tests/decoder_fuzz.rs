//! Property tests of the request decoder (the fuzz target of the wire contract): any bytes decode
//! to a request or a `bad_request` error, never a panic; valid requests round-trip; and a valid
//! request with one byte changed or cut short still never panics.

use fowm_proto::{
    decode, encode, Array, BatchItem, BatchRequest, EnvId, EnvOptions, ErrorCode, MakeRequest,
    ObsMode, RenderRequest, ResetRequest, StepRequest,
};
use proptest::prelude::*;

/// Decodes `bytes` as every request type; each must be Ok or a bad_request naming the body.
fn decode_as_every_request(bytes: &[u8]) {
    fn check<T: serde::de::DeserializeOwned>(bytes: &[u8], what: &str) {
        if let Err(e) = decode::<T>(bytes, what) {
            assert_eq!(e.code, ErrorCode::BadRequest, "{what}: {e}");
            assert!(e.message.contains(what), "{what}: {e}");
        }
    }
    check::<MakeRequest>(bytes, "make request");
    check::<ResetRequest>(bytes, "reset request");
    check::<StepRequest>(bytes, "step request");
    check::<RenderRequest>(bytes, "render request");
    check::<BatchRequest>(bytes, "batch request");
    check::<fowm_proto::Empty>(bytes, "spec request");
    check::<fowm_proto::Caller>(bytes, "caller");
}

fn action() -> impl Strategy<Value = Array> {
    prop::collection::vec(any::<f32>(), 0..8).prop_map(Array::from_f32)
}

fn env_id() -> impl Strategy<Value = EnvId> {
    any::<u128>().prop_map(|n| format!("{n:032x}").parse().unwrap())
}

fn batch_item() -> impl Strategy<Value = BatchItem> {
    prop_oneof![
        (env_id(), any::<Option<u64>>()).prop_map(|(id, seed)| BatchItem::reset(id, seed)),
        (env_id(), action()).prop_map(|(id, a)| BatchItem::step(id, a)),
    ]
}

fn make_request() -> impl Strategy<Value = MakeRequest> {
    (
        "[a-z/_-]{0,24}",
        0u32..2000,
        0u32..100,
        0u32..40,
        0usize..3,
        prop::option::of("[0-9a-f]{1,32}"),
    )
        .prop_map(|(task, image_size, action_repeat, frame_stack, obs, owner)| MakeRequest {
            task,
            options: EnvOptions {
                obs: [ObsMode::State, ObsMode::Rgb, ObsMode::All][obs],
                image_size,
                action_repeat,
                frame_stack,
                robot: Default::default(),
            },
            owner,
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..256)) {
        decode_as_every_request(&bytes);
    }

    #[test]
    fn valid_requests_round_trip(
        make in make_request(),
        items in prop::collection::vec(batch_item(), 0..6),
        seed in any::<Option<u64>>(),
        size in any::<u32>(),
    ) {
        prop_assert_eq!(decode::<MakeRequest>(&encode(&make), "make").unwrap(), make);
        let batch = BatchRequest { items };
        let back: BatchRequest = decode(&encode(&batch), "batch").unwrap();
        // NaN actions compare unequal: compare the encodings instead.
        prop_assert_eq!(encode(&back), encode(&batch));
        prop_assert_eq!(decode::<ResetRequest>(&encode(&ResetRequest { seed }), "reset").unwrap().seed, seed);
        prop_assert_eq!(decode::<RenderRequest>(&encode(&RenderRequest { size }), "render").unwrap().size, size);
    }

    #[test]
    fn mutated_valid_requests_never_panic(
        make in make_request(),
        items in prop::collection::vec(batch_item(), 1..4),
        at in any::<prop::sample::Index>(),
        byte in any::<u8>(),
        cut in any::<bool>(),
    ) {
        for mut bytes in [encode(&make), encode(&BatchRequest { items: items.clone() })] {
            let i = at.index(bytes.len());
            if cut { bytes.truncate(i) } else { bytes[i] = byte }
            decode_as_every_request(&bytes);
        }
    }
}
