//! `XarmDriver`: a client of the xArm controller's command port (REFERENCE.md §4): connect, version,
//! motion enable, mode and state, error and warning codes, linear and servo moves, the TCP pose and
//! joints, and the gripper through the RS-485 pass-through; [`ReportStream`] follows the report
//! stream. Every failure is a [`DriverError`]
//! naming the register and, for controller errors, the controller's own codes.

use super::protocol::{
    f32s_from_bytes, f32s_to_bytes, gripper, register, robot_state, state_bits, Frame, Reply,
    Report, PROTOCOL_ID,
};
use fowm_proto::{Error, ErrorCode};
use std::io::BufReader;
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

/// What went wrong talking to the controller.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DriverError {
    /// The TCP connection could not be made, or broke.
    #[error("controller {address}: connection failed: {reason}")]
    Connection { address: String, reason: String },
    /// No reply within the timeout.
    #[error("controller {address}: no reply to register {register} within {timeout_ms} ms")]
    Timeout { address: String, register: u8, timeout_ms: u64 },
    /// The reply did not follow the protocol.
    #[error("controller {address}: bad reply to register {register}: {reason}")]
    Protocol { address: String, register: u8, reason: String },
    /// A motion command arrived while the controller was not ready to move (motion disabled,
    /// stopped, or in error).
    #[error("controller {address}: not ready to move (register {register}); enable motion and set the run state")]
    NotReady { address: String, register: u8 },
    /// The controller has an error or warning code set, or refused the command.
    #[error(
        "controller {address}: register {register} answered with error code {error_code}, \
         warning code {warn_code}{}", if *.invalid { " (invalid command)" } else { "" }
    )]
    Controller { address: String, register: u8, error_code: u8, warn_code: u8, invalid: bool },
}

impl From<DriverError> for Error {
    fn from(e: DriverError) -> Self {
        Error::new(ErrorCode::RobotError, e.to_string())
    }
}

/// The controller's status read by [`XarmDriver::status`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ControllerStatus {
    pub state: u8,
    pub error_code: u8,
    pub warn_code: u8,
}

/// A connection to one xArm controller.
pub struct XarmDriver {
    address: String,
    reader: BufReader<TcpStream>,
    writer: TcpStream,
    transaction: u16,
    timeout: Duration,
}

impl XarmDriver {
    /// Connects to the controller at `address` (`host` or `host:port`; port 502 by default).
    pub fn connect(address: &str, timeout: Duration) -> Result<Self, DriverError> {
        let address =
            if address.contains(':') { address.to_owned() } else { format!("{address}:502") };
        let failed = |reason: String| DriverError::Connection { address: address.clone(), reason };
        let stream = open_tcp(&address, timeout)?;
        stream.set_nodelay(true).map_err(|e| failed(e.to_string()))?;
        stream.set_read_timeout(Some(timeout)).map_err(|e| failed(e.to_string()))?;
        stream.set_write_timeout(Some(timeout)).map_err(|e| failed(e.to_string()))?;
        let writer = stream.try_clone().map_err(|e| failed(e.to_string()))?;
        Ok(Self { address, reader: BufReader::new(stream), writer, transaction: 1, timeout })
    }

    /// The controller's address, `host:port`.
    pub fn address(&self) -> &str {
        &self.address
    }

    /// Replaces a broken connection with a new one to the same controller.
    pub fn reconnect(&mut self) -> Result<(), DriverError> {
        *self = Self::connect(&self.address, self.timeout)?;
        Ok(())
    }

    /// Sends one command and returns its reply's parameters; a reply with the error, warning or
    /// invalid bit set becomes [`DriverError::Controller`] with the controller's codes.
    pub fn call(&mut self, register: u8, params: &[u8]) -> Result<Vec<u8>, DriverError> {
        let reply = self.exchange(register, params)?;
        let flagged = reply.state & (state_bits::ERROR | state_bits::WARNING | state_bits::INVALID);
        if flagged != 0 && register != register::GET_ERROR {
            return Err(self.controller_error(register, reply.state));
        }
        Ok(reply.params)
    }

    /// The [`DriverError::Controller`] of a reply to `register` whose state byte flags a
    /// problem, with the controller's error and warning codes read now.
    fn controller_error(&mut self, register: u8, state: u8) -> DriverError {
        let (error_code, warn_code) = self.error_codes().unwrap_or((0, 0));
        DriverError::Controller {
            address: self.address.clone(),
            register,
            error_code,
            warn_code,
            invalid: state & state_bits::INVALID != 0,
        }
    }

    /// One request and its reply, checked against the request's transaction, protocol and register.
    fn exchange(&mut self, register: u8, params: &[u8]) -> Result<Reply, DriverError> {
        let transaction = self.transaction;
        self.transaction = if self.transaction == u16::MAX { 1 } else { self.transaction + 1 };
        let request = Frame { transaction, protocol: PROTOCOL_ID, register, body: params.to_vec() };
        request.write(&mut self.writer).map_err(|e| self.io_error(register, e))?;
        let deadline = Instant::now() + self.timeout;
        loop {
            let frame = match Frame::read(&mut self.reader) {
                Ok(Some(frame)) => frame,
                Ok(None) => {
                    return Err(DriverError::Connection {
                        address: self.address.clone(),
                        reason: "the controller closed the connection".into(),
                    })
                }
                Err(e) => return Err(self.io_error(register, e)),
            };
            // A reply to an earlier, timed-out request: skip it.
            if frame.transaction != transaction && Instant::now() < deadline {
                continue;
            }
            let bad = |reason: String| DriverError::Protocol {
                address: self.address.clone(),
                register,
                reason,
            };
            if frame.transaction != transaction {
                return Err(bad(format!(
                    "transaction {} instead of {transaction}",
                    frame.transaction
                )));
            }
            if frame.protocol != PROTOCOL_ID || frame.register != register {
                return Err(bad(format!(
                    "protocol {} register {} instead of {PROTOCOL_ID} {register}",
                    frame.protocol, frame.register
                )));
            }
            return Reply::parse(&frame).map_err(|e| bad(e.to_string()));
        }
    }

    fn io_error(&self, register: u8, e: std::io::Error) -> DriverError {
        match e.kind() {
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => DriverError::Timeout {
                address: self.address.clone(),
                register,
                timeout_ms: self.timeout.as_millis() as u64,
            },
            std::io::ErrorKind::InvalidData => DriverError::Protocol {
                address: self.address.clone(),
                register,
                reason: e.to_string(),
            },
            _ => DriverError::Connection { address: self.address.clone(), reason: e.to_string() },
        }
    }

    fn floats(&mut self, register: u8, params: &[u8], n: usize) -> Result<Vec<f32>, DriverError> {
        let reply = self.call(register, params)?;
        f32s_from_bytes(&reply, n).map_err(|e| DriverError::Protocol {
            address: self.address.clone(),
            register,
            reason: e.to_string(),
        })
    }

    /// The controller's firmware version string.
    pub fn version(&mut self) -> Result<String, DriverError> {
        let reply = self.call(register::GET_VERSION, &[])?;
        let text: Vec<u8> = reply.into_iter().take_while(|&b| b != 0).collect();
        Ok(String::from_utf8_lossy(&text).trim().to_owned())
    }

    /// Enables (or disables) the motors of every axis.
    pub fn motion_enable(&mut self, enable: bool) -> Result<(), DriverError> {
        self.call(register::MOTION_ENABLE, &[8, enable as u8]).map(drop)
    }

    /// Sets the motion mode ([`super::protocol::mode`]).
    pub fn set_mode(&mut self, mode: u8) -> Result<(), DriverError> {
        self.call(register::SET_MODE, &[mode]).map(drop)
    }

    /// Sets the state: run, pause or stop ([`super::protocol::set_state`]).
    pub fn set_state(&mut self, state: u8) -> Result<(), DriverError> {
        self.call(register::SET_STATE, &[state]).map(drop)
    }

    /// The controller's state ([`super::protocol::robot_state`]).
    pub fn state(&mut self) -> Result<u8, DriverError> {
        let reply = self.call(register::GET_STATE, &[])?;
        reply.first().copied().ok_or_else(|| DriverError::Protocol {
            address: self.address.clone(),
            register: register::GET_STATE,
            reason: "an empty state reply".into(),
        })
    }

    /// The controller's error and warning codes (0 when none).
    pub fn error_codes(&mut self) -> Result<(u8, u8), DriverError> {
        let reply = self.exchange(register::GET_ERROR, &[])?;
        match reply.params.as_slice() {
            [error, warn, ..] => Ok((*error, *warn)),
            _ => Err(DriverError::Protocol {
                address: self.address.clone(),
                register: register::GET_ERROR,
                reason: "an error-code reply shorter than 2 bytes".into(),
            }),
        }
    }

    /// State and codes in one read.
    pub fn status(&mut self) -> Result<ControllerStatus, DriverError> {
        let state = self.exchange(register::GET_STATE, &[])?;
        let (error_code, warn_code) = self.error_codes()?;
        Ok(ControllerStatus {
            state: state.params.first().copied().unwrap_or(0),
            error_code,
            warn_code,
        })
    }

    /// Clears the controller's error (motion must be enabled again afterwards).
    pub fn clean_error(&mut self) -> Result<(), DriverError> {
        self.exchange(register::CLEAN_ERROR, &[]).map(drop)
    }

    /// Clears the controller's warning.
    pub fn clean_warn(&mut self) -> Result<(), DriverError> {
        self.exchange(register::CLEAN_WARN, &[]).map(drop)
    }

    /// Clears errors and warnings, enables motion, position mode, run state.
    pub fn arm(&mut self) -> Result<(), DriverError> {
        self.clean_error()?;
        self.clean_warn()?;
        self.resume()
    }

    /// Enables motion, position mode, run state, clearing nothing: a controller with an error or
    /// warning set refuses (as [`DriverError::Controller`]).
    pub fn resume(&mut self) -> Result<(), DriverError> {
        self.motion_enable(true)?;
        self.set_mode(super::protocol::mode::POSITION)?;
        self.set_state(super::protocol::set_state::RUN)
    }

    /// Queues a straight-line move of the TCP to `pose` (x, y, z in mm; roll, pitch, yaw in rad)
    /// at `speed` mm/s and `acceleration` mm/s².
    pub fn move_line(
        &mut self,
        pose: [f32; 6],
        speed: f32,
        acceleration: f32,
    ) -> Result<(), DriverError> {
        let mut params = pose.to_vec();
        params.extend([speed, acceleration, 0.0]);
        self.motion(register::MOVE_LINE, &f32s_to_bytes(&params))
    }

    /// A motion command: refused with [`DriverError::NotReady`] when the controller cannot move.
    fn motion(&mut self, register: u8, params: &[u8]) -> Result<(), DriverError> {
        let reply = self.exchange(register, params)?;
        if reply.state & (state_bits::ERROR | state_bits::INVALID) != 0 {
            return Err(self.controller_error(register, reply.state));
        }
        if reply.state & state_bits::NOT_READY != 0 {
            return Err(DriverError::NotReady { address: self.address.clone(), register });
        }
        Ok(())
    }

    /// Sends a servo target of the TCP (mode 1): the controller moves there at once.
    pub fn servo_cartesian(&mut self, pose: [f32; 6]) -> Result<(), DriverError> {
        let mut params = pose.to_vec();
        params.extend([0.0, 0.0, 0.0]);
        self.motion(register::SERVO_CARTESIAN, &f32s_to_bytes(&params))
    }

    /// The TCP pose: x, y, z (mm), roll, pitch, yaw (rad).
    pub fn tcp_pose(&mut self) -> Result<[f32; 6], DriverError> {
        let v = self.floats(register::GET_TCP_POSE, &[], 6)?;
        Ok(std::array::from_fn(|i| v[i]))
    }

    /// The seven joint angles (rad).
    pub fn joints(&mut self) -> Result<[f32; 7], DriverError> {
        let v = self.floats(register::GET_JOINT_POS, &[], 7)?;
        Ok(std::array::from_fn(|i| v[i]))
    }

    /// Waits until the controller is no longer moving, polling its state; any error code ends the
    /// wait with [`DriverError::Controller`].
    pub fn wait_until_still(&mut self, timeout: Duration) -> Result<(), DriverError> {
        let deadline = Instant::now() + timeout;
        loop {
            let status = self.status()?;
            if status.error_code != 0 {
                return Err(DriverError::Controller {
                    address: self.address.clone(),
                    register: register::GET_STATE,
                    error_code: status.error_code,
                    warn_code: status.warn_code,
                    invalid: false,
                });
            }
            if status.state != robot_state::MOVING {
                return Ok(());
            }
            if Instant::now() >= deadline {
                return Err(DriverError::Timeout {
                    address: self.address.clone(),
                    register: register::GET_STATE,
                    timeout_ms: timeout.as_millis() as u64,
                });
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// One Modbus RTU exchange with the gripper through the RS-485 pass-through; returns the
    /// gripper's RTU reply.
    fn gripper_rtu(&mut self, rtu: &[u8]) -> Result<Vec<u8>, DriverError> {
        let mut params = vec![gripper::HOST];
        params.extend_from_slice(rtu);
        let reply = self.call(register::TGPIO_COM, &params)?;
        // The reply echoes the host id, then the RTU frame.
        let rtu_reply = reply.get(1..).unwrap_or_default();
        let (function, payload) =
            gripper::parse(rtu_reply).map_err(|reason| DriverError::Protocol {
                address: self.address.clone(),
                register: register::TGPIO_COM,
                reason,
            })?;
        if function & 0x80 != 0 {
            return Err(DriverError::Protocol {
                address: self.address.clone(),
                register: register::TGPIO_COM,
                reason: format!(
                    "the gripper refused function {:#04x} (exception {:?})",
                    function & 0x7F,
                    payload.first()
                ),
            });
        }
        Ok(payload.to_vec())
    }

    /// Sets the tool port to the gripper's baud rate if it is not set already (registers 128 and
    /// 127, then a soft reboot of the tool port).
    pub fn ensure_gripper_baud(&mut self) -> Result<(), DriverError> {
        let reply = self.call(register::TGPIO_READ, &[gripper::HOST, 0x0A, 0x0B])?;
        let index = match reply.as_slice() {
            [a, b, c, d, ..] => i32::from_be_bytes([*a, *b, *c, *d]),
            _ => {
                return Err(DriverError::Protocol {
                    address: self.address.clone(),
                    register: register::TGPIO_READ,
                    reason: "a baud-rate reply shorter than 4 bytes".into(),
                })
            }
        };
        if index != gripper::BAUD_INDEX {
            let mut set = vec![gripper::HOST, 0x1A, 0x0B];
            set.extend_from_slice(&(gripper::BAUD_INDEX as f32).to_le_bytes());
            self.call(register::TGPIO_WRITE, &set)?;
            std::thread::sleep(Duration::from_millis(300));
            let mut reboot = vec![gripper::HOST, 0x06, 0x07];
            reboot.extend_from_slice(&1.0f32.to_le_bytes());
            self.call(register::TGPIO_WRITE, &reboot)?;
            std::thread::sleep(Duration::from_secs(1));
        }
        Ok(())
    }

    /// Enables (or disables) the gripper (setting the tool port's baud rate first).
    pub fn gripper_enable(&mut self, enable: bool) -> Result<(), DriverError> {
        self.ensure_gripper_baud()?;
        self.gripper_rtu(&gripper::write_registers(gripper::REG_ENABLE, &[enable as u16])).map(drop)
    }

    /// Sets the gripper's target opening (0 closed … 850 open).
    pub fn gripper_set_position(&mut self, position: i32) -> Result<(), DriverError> {
        let words = gripper::position_words(position.clamp(0, gripper::OPEN));
        self.gripper_rtu(&gripper::write_registers(gripper::REG_TARGET, &words)).map(drop)
    }

    /// The gripper's current opening (0 closed … 850 open).
    pub fn gripper_position(&mut self) -> Result<i32, DriverError> {
        let payload = self.gripper_rtu(&gripper::read_registers(gripper::REG_POSITION, 2))?;
        match payload.as_slice() {
            [4, a, b, c, d, ..] => Ok(i32::from_be_bytes([*a, *b, *c, *d])),
            other => Err(DriverError::Protocol {
                address: self.address.clone(),
                register: register::TGPIO_COM,
                reason: format!("a gripper position reply of {} bytes", other.len()),
            }),
        }
    }
}

/// A TCP connection to `address` (`host:port`) within `timeout`.
fn open_tcp(address: &str, timeout: Duration) -> Result<TcpStream, DriverError> {
    let failed = |reason: String| DriverError::Connection { address: address.to_owned(), reason };
    let socket = address
        .to_socket_addrs()
        .map_err(|e| failed(e.to_string()))?
        .next()
        .ok_or_else(|| failed("the address resolves to nothing".into()))?;
    TcpStream::connect_timeout(&socket, timeout).map_err(|e| failed(e.to_string()))
}

/// The controller's report stream (TCP 30001 normal, 30002 rich): a thread reads every frame and
/// keeps the latest, so the state, pose and codes are at hand without a command round trip.
pub struct ReportStream {
    latest: std::sync::Arc<std::sync::Mutex<Option<Report>>>,
    stream: TcpStream,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ReportStream {
    /// Connects to the report stream at `address` (`host:port`).
    pub fn connect(address: &str, timeout: Duration) -> Result<Self, DriverError> {
        let failed =
            |reason: String| DriverError::Connection { address: address.to_owned(), reason };
        let stream = open_tcp(address, timeout)?;
        let mut reader = stream.try_clone().map_err(|e| failed(e.to_string()))?;
        let latest = std::sync::Arc::new(std::sync::Mutex::new(None));
        let sink = latest.clone();
        let thread = std::thread::spawn(move || {
            while let Ok(Some(report)) = Report::read(&mut reader) {
                *sink.lock().unwrap_or_else(|p| p.into_inner()) = Some(report);
            }
        });
        Ok(Self { latest, stream, thread: Some(thread) })
    }

    /// The latest report frame, once one has arrived.
    pub fn latest(&self) -> Option<Report> {
        self.latest.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Whether the stream still delivers (the reading thread has not ended).
    pub fn is_open(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }
}

impl Drop for ReportStream {
    fn drop(&mut self) {
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}
