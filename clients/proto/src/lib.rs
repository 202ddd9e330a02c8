//! fowm-proto: the wire contract between fowm servers, agents and clients.
//!
//! Pure data (serde only): key expressions ([`keys`]), request and reply bodies ([`message`]), arrays
//! ([`array`]), spaces ([`space`]), error codes ([`error`]), signed requests' bytes ([`signing`]) and
//! the MessagePack codec ([`codec`]).
//! docs/protocol.md is the human-readable spec of the same contract.

pub mod agent;
pub mod array;
pub mod codec;
pub mod error;
pub mod ids;
pub mod keys;
pub mod message;
pub mod signing;
pub mod space;

pub use agent::{
    ActReply, ActRequest, AgentOp, AgentStatus, ObserveReply, ObserveRequest, SaveReply,
};
pub use array::{Array, ArrayData, ArrayError, DType, FieldSpec};
pub use codec::{decode, encode, encode_batch_reply};
pub use error::{Error, ErrorCode};
pub use ids::{ClientKey, EnvId};
pub use keys::{Addressed, EnvOp, Keys, Route, ServerOp, DEFAULT_NAMESPACE};
pub use message::*;
pub use signing::{Identity, PublicKey, ReplySeal, SealedError, Signature};
pub use space::{BoxSpace, DictSpace, Space};

/// The protocol version servers report in `info`.
pub const PROTOCOL_VERSION: &str = "2";

/// The largest request body a server accepts, in bytes (a `too_large` error beyond).
pub const MAX_REQUEST_BYTES: usize = 1 << 20;

/// The largest caller attachment a server accepts, in bytes (a `too_large` error beyond).
pub const MAX_ATTACHMENT_BYTES: usize = 1024;

/// The longest timeout a caller may ask a server to honour, in milliseconds (larger ones are
/// capped here: an hour).
pub const MAX_TIMEOUT_MS: u64 = 3_600_000;

/// How long a listener (server, router, agent service, gym server) waits for a new connection to
/// finish zenoh's handshake before closing it, in ms (zenoh's default: 10 s). Silent connections
/// hold one of [`ACCEPT_PENDING`] places until then.
pub const ACCEPT_TIMEOUT_MS: u64 = 2_000;

/// Connections a listener lets be mid-handshake at once (zenoh's default: 100); more are closed
/// at once. An attacker must hold this many silent connections, re-opened every
/// [`ACCEPT_TIMEOUT_MS`], to lock new clients out: past that, a host firewall's per-source
/// connection limit is the defence (docs/server.md).
pub const ACCEPT_PENDING: usize = 256;

/// Callers an agent service keeps an episode and planner state for at once (those silent past its
/// idle timeout are forgotten to make room).
pub const MAX_AGENT_CALLERS: usize = 64;

/// `make`s a server runs at once, each on a thread of its own (connecting to a controller that
/// never answers takes seconds); more are answered `busy`.
pub const MAX_MAKES_IN_FLIGHT: usize = 4;
