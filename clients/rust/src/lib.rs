//! fowm-client: talk to fowm servers over zenoh from Rust.
//!
//! [`Client`] joins a namespace and finds servers; [`RemoteEnv`] is an env instance on a server and
//! implements the same [`fowm_envs::Env`] trait as in-process envs; [`session`] holds the zenoh
//! options servers and clients share; [`AgentClient`] talks to an agent service (`fowm-agent serve`).

pub mod agent;
pub mod client;
pub mod freshness;
pub mod known_servers;
pub mod remote_env;
pub mod session;
pub mod signing;

pub use agent::AgentClient;
pub use client::{
    caller_of, name_holder, read_key_file, send_reply, Client, ServerListing, SilentServer,
    DEFAULT_TIMEOUT,
};
pub use remote_env::RemoteEnv;
pub use session::{
    is_local_endpoint, listener_settings, Mode, SessionOptions, REQUESTS_ONLY_RX_BYTES,
};
pub use signing::SigningKey;
