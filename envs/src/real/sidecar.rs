//! The twin's side channel (TCP, default port 30010): what a real lab gets from its camera, its
//! operator and its hands, the twin gives over this link: camera frames of the twin's scene, the
//! scene's ground truth (for the `twin` reward and the scripted expert) and re-arranging the objects
//! between episodes. Frames are a u32 big-endian length and a MessagePack body. The twin serves it
//! on loopback only, and a connection's first request must be [`SideRequest::Hello`] with the
//! token the twin printed at start: any other process on the machine is turned away.

use fowm_proto::Error;
use serde::{Deserialize, Serialize};
use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

/// The side channel's default port.
pub const DEFAULT_PORT: u16 = 30010;
/// The shortest token a twin's side channel takes (the robot config's `twin_token` too).
pub const MIN_TOKEN_LEN: usize = 16;
/// The largest side-channel frame (a 1024² RGB image and its envelope).
pub const MAX_FRAME: usize = 3 * 1024 * 1024 + 4096;

/// A request to the twin's side channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum SideRequest {
    /// The first request of a connection: the twin's token (`fowm-server twin` prints it).
    Hello { token: String },
    /// The external camera's view, `size`² RGB (interleaved, top row first).
    Frame { size: u32 },
    /// The scene's ground truth.
    Truth,
    /// Puts the task objects at new places drawn with `seed` (the lab assistant between episodes).
    Arrange { seed: u64 },
    /// Raises a controller error with this code (fault drills and tests), as a real fault would.
    Fault { error_code: u8 },
}

/// The twin scene's ground truth; positions in the robot base frame, metres.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// The scene variant, e.g. `"reach"` or `"pick-distractors"`.
    pub scene: String,
    /// The tool centre point.
    pub tcp: [f64; 3],
    /// The task object (held prism or bottle for reach, the object to pick otherwise).
    pub object: [f64; 3],
    /// Height of the object's lowest point above the table (metres).
    pub object_clearance: f64,
    /// Where the object rested when the scene was last arranged.
    pub object_start: [f64; 3],
    /// The reach target's centre (the blue square); zeros for pick scenes.
    pub target: [f64; 3],
    /// Half side of the reach target square.
    pub target_half_size: f64,
    /// Both finger pads touch the object.
    pub grasped: bool,
}

/// A reply from the twin's side channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum SideReply {
    Frame {
        size: u32,
        #[serde(with = "serde_bytes")]
        rgb: Vec<u8>,
    },
    Truth(Truth),
    Arranged,
    /// The token was right: the connection may send requests.
    Welcome,
    Error {
        message: String,
    },
}

/// Writes one side-channel frame.
pub fn write_message<T: Serialize>(stream: &mut impl Write, message: &T) -> std::io::Result<()> {
    let body = rmp_serde::to_vec_named(message)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()))?;
    stream.write_all(&(body.len() as u32).to_be_bytes())?;
    stream.write_all(&body)?;
    stream.flush()
}

/// Reads one side-channel frame; `Ok(None)` at a clean end of stream.
pub fn read_message<T: for<'de> Deserialize<'de>>(
    stream: &mut impl Read,
) -> std::io::Result<Option<T>> {
    let mut length = [0u8; 4];
    match stream.read_exact(&mut length) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let length = u32::from_be_bytes(length) as usize;
    if length > MAX_FRAME {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("a side-channel frame of {length} bytes exceeds {MAX_FRAME}"),
        ));
    }
    let mut body = vec![0u8; length];
    stream.read_exact(&mut body)?;
    rmp_serde::from_slice(&body)
        .map(Some)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()))
}

/// A connection to a twin's side channel.
pub struct SideChannel {
    address: String,
    token: String,
    stream: Option<TcpStream>,
    timeout: Duration,
}

impl SideChannel {
    /// A link to the side channel at `address` (`host:port`) with the twin's `token`, connected
    /// (and greeted) on first use.
    pub fn new(address: impl Into<String>, token: impl Into<String>) -> Self {
        Self {
            address: address.into(),
            token: token.into(),
            stream: None,
            timeout: Duration::from_secs(5),
        }
    }

    pub fn address(&self) -> &str {
        &self.address
    }

    /// Sends `request` and returns the twin's reply; reconnects once if the link was lost.
    pub fn call(&mut self, request: &SideRequest) -> Result<SideReply, Error> {
        match self.try_call(request) {
            Ok(reply) => Ok(reply),
            Err(_) => {
                self.stream = None;
                self.try_call(request).map_err(|e| {
                    Error::internal(format!("the twin's side channel at {}: {e}", self.address))
                })
            }
        }
    }

    fn try_call(&mut self, request: &SideRequest) -> std::io::Result<SideReply> {
        if self.stream.is_none() {
            let address =
                self.address.to_socket_addrs()?.next().ok_or(std::io::ErrorKind::NotFound)?;
            let stream = TcpStream::connect_timeout(&address, self.timeout)?;
            stream.set_read_timeout(Some(self.timeout))?;
            stream.set_write_timeout(Some(self.timeout))?;
            stream.set_nodelay(true)?;
            let mut stream = stream;
            write_message(&mut stream, &SideRequest::Hello { token: self.token.clone() })?;
            match read_message::<SideReply>(&mut stream)? {
                Some(SideReply::Welcome) => {}
                _ => {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::PermissionDenied,
                        "the twin refused the token (see the robot config's twin_token)",
                    ))
                }
            }
            self.stream = Some(stream);
        }
        let stream = self.stream.as_mut().expect("connected above");
        write_message(stream, request)?;
        read_message(stream)?.ok_or_else(|| std::io::ErrorKind::UnexpectedEof.into())
    }

    /// The scene's ground truth.
    pub fn truth(&mut self) -> Result<Truth, Error> {
        match self.call(&SideRequest::Truth)? {
            SideReply::Truth(truth) => Ok(truth),
            other => Err(unexpected(&self.address, &other)),
        }
    }

    /// A `size`² RGB frame of the twin's external camera.
    pub fn frame(&mut self, size: u32) -> Result<Vec<u8>, Error> {
        match self.call(&SideRequest::Frame { size })? {
            SideReply::Frame { rgb, .. } => Ok(rgb),
            other => Err(unexpected(&self.address, &other)),
        }
    }

    /// Raises a controller error in the twin.
    pub fn fault(&mut self, error_code: u8) -> Result<(), Error> {
        match self.call(&SideRequest::Fault { error_code })? {
            SideReply::Arranged => Ok(()),
            other => Err(unexpected(&self.address, &other)),
        }
    }

    /// Re-arranges the twin's task objects.
    pub fn arrange(&mut self, seed: u64) -> Result<(), Error> {
        match self.call(&SideRequest::Arrange { seed })? {
            SideReply::Arranged => Ok(()),
            other => Err(unexpected(&self.address, &other)),
        }
    }
}

/// The twin's external camera, as a [`Camera`](super::camera::Camera): frames of `native`² pixels.
pub struct TwinCamera {
    side: SideChannel,
    native: u32,
}

impl TwinCamera {
    pub fn new(side: SideChannel, native: u32) -> Self {
        Self { side, native }
    }
}

impl super::camera::Camera for TwinCamera {
    fn frame(&mut self) -> Result<super::camera::RgbFrame, Error> {
        let size = self.native as usize;
        super::camera::RgbFrame::new(size, size, self.side.frame(self.native)?)
    }

    fn describe(&self) -> String {
        format!("the twin's camera at {} ({}²)", self.side.address(), self.native)
    }
}

fn unexpected(address: &str, reply: &SideReply) -> Error {
    match reply {
        SideReply::Error { message } => {
            Error::internal(format!("the twin at {address} answered: {message}"))
        }
        SideReply::Frame { .. } => {
            Error::internal(format!("the twin at {address} answered a frame"))
        }
        other => Error::internal(format!("the twin at {address} answered {other:?}")),
    }
}
