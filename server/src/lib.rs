//! fowm-server: hosts fowm environments over zenoh.
//!
//! - [`host`]: the env instances, one isolated worker thread each;
//! - [`limits`]: what a server allows, globally and per client, and what make options cost;
//! - [`gate`]: fair turns between clients for renders;
//! - [`service`]: the zenoh session, queryable, liveliness token and query routing;
//! - [`calibrate`]: `fowm-server calibrate`, the vision reward's view of a camera frame;
//! - [`cli`]: the command line of the `fowm-server` binary;
//! - [`python`]: `fowm-server python-constants`, the wire's constants as a Python module;
//! - [`snapshot`]: `fowm-server render`, frames and expert episodes as PNG and GIF files;
//! - [`twin`]: `fowm-server twin`, the xArm controller twin.

pub mod calibrate;
pub mod cli;
pub mod gate;
pub mod host;
pub mod limits;
pub mod python;
pub mod service;
pub mod snapshot;
pub mod twin;

pub use host::Host;
pub use service::{Server, ServerConfig};
