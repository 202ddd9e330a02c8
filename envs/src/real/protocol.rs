//! The xArm controller's wire protocol (REFERENCE.md §4): command frames on TCP 502, the gripper's
//! Modbus RTU frames carried inside them, and the report stream on TCP 30001. Shared by the driver
//! (client side) and the twin (controller side), so both speak exactly the same bytes.

use std::io::{self, Read, Write};

/// The protocol id of the controller's private Modbus-TCP dialect.
pub const PROTOCOL_ID: u16 = 2;
/// Bytes of a frame header: transaction id, protocol id, length (u16 BE each).
pub const HEADER_LEN: usize = 6;
/// The largest frame body the driver or twin accepts (the longest register reply is ~300 bytes).
pub const MAX_BODY: usize = 2048;

/// Bits of a reply's state byte.
pub mod state_bits {
    /// The controller has an error code set.
    pub const ERROR: u8 = 0x40;
    /// The controller has a warning code set.
    pub const WARNING: u8 = 0x20;
    /// The controller is not ready to move (motion disabled or not in the run state).
    pub const NOT_READY: u8 = 0x10;
    /// The command was invalid (unknown register or bad parameters).
    pub const INVALID: u8 = 0x08;
}

/// Register numbers (function codes) of the commands used here.
pub mod register {
    pub const GET_VERSION: u8 = 1;
    pub const GET_ROBOT_SN: u8 = 2;
    pub const SYSTEM_CONTROL: u8 = 10;
    pub const MOTION_ENABLE: u8 = 11;
    pub const SET_STATE: u8 = 12;
    pub const GET_STATE: u8 = 13;
    pub const GET_CMDNUM: u8 = 14;
    pub const GET_ERROR: u8 = 15;
    pub const CLEAN_ERROR: u8 = 16;
    pub const CLEAN_WARN: u8 = 17;
    pub const SET_BRAKE: u8 = 18;
    pub const SET_MODE: u8 = 19;
    pub const MOVE_LINE: u8 = 21;
    pub const SERVO_CARTESIAN: u8 = 30;
    pub const GET_TCP_POSE: u8 = 41;
    pub const GET_JOINT_POS: u8 = 42;
    pub const TGPIO_COM: u8 = 124;
    pub const TGPIO_WRITE: u8 = 127;
    pub const TGPIO_READ: u8 = 128;
    pub const FEEDBACK_CHECK: u8 = 253;
    pub const SET_FEEDBACK_TYPE: u8 = 254;
}

/// Controller states (register 13 and the report stream).
pub mod robot_state {
    pub const MOVING: u8 = 1;
    pub const SLEEPING: u8 = 2;
    pub const SUSPENDED: u8 = 3;
    pub const STOPPING: u8 = 4;
}

/// Arguments of `set state` (register 12).
pub mod set_state {
    pub const RUN: u8 = 0;
    pub const PAUSE: u8 = 3;
    pub const STOP: u8 = 4;
}

/// Controller modes (register 19).
pub mod mode {
    pub const POSITION: u8 = 0;
    pub const SERVO: u8 = 1;
    pub const CARTESIAN_VELOCITY: u8 = 5;
}

/// One command frame: a request (client → controller) or its reply.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frame {
    pub transaction: u16,
    pub protocol: u16,
    pub register: u8,
    /// For replies, the state byte comes first in `body`; see [`Reply`].
    pub body: Vec<u8>,
}

impl Frame {
    /// The frame's bytes: header, register, body.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_LEN + 1 + self.body.len());
        out.extend_from_slice(&self.transaction.to_be_bytes());
        out.extend_from_slice(&self.protocol.to_be_bytes());
        out.extend_from_slice(&((1 + self.body.len()) as u16).to_be_bytes());
        out.push(self.register);
        out.extend_from_slice(&self.body);
        out
    }

    /// Reads one frame; `Ok(None)` at a clean end of stream before the first byte.
    pub fn read(reader: &mut impl Read) -> io::Result<Option<Self>> {
        let mut header = [0u8; HEADER_LEN];
        if !read_full_or_eof(reader, &mut header)? {
            return Ok(None);
        }
        let transaction = u16::from_be_bytes([header[0], header[1]]);
        let protocol = u16::from_be_bytes([header[2], header[3]]);
        let length = u16::from_be_bytes([header[4], header[5]]) as usize;
        if length == 0 || length > MAX_BODY {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("frame length {length} is outside 1..={MAX_BODY}"),
            ));
        }
        let mut rest = vec![0u8; length];
        reader.read_exact(&mut rest)?;
        let register = rest[0];
        rest.remove(0);
        Ok(Some(Self { transaction, protocol, register, body: rest }))
    }

    pub fn write(&self, writer: &mut impl Write) -> io::Result<()> {
        writer.write_all(&self.encode())?;
        writer.flush()
    }
}

/// Fills `buf`; false when the stream ended before its first byte.
fn read_full_or_eof(reader: &mut impl Read, buf: &mut [u8]) -> io::Result<bool> {
    let mut filled = 0;
    while filled < buf.len() {
        match reader.read(&mut buf[filled..]) {
            Ok(0) if filled == 0 => return Ok(false),
            Ok(0) => return Err(io::ErrorKind::UnexpectedEof.into()),
            Ok(n) => filled += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(true)
}

/// A decoded reply: the state byte and the parameters after it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Reply {
    pub state: u8,
    pub params: Vec<u8>,
}

impl Reply {
    /// The reply frame answering `request` with `state` and `params`.
    pub fn frame(request: &Frame, state: u8, params: &[u8]) -> Frame {
        let mut body = Vec::with_capacity(1 + params.len());
        body.push(state);
        body.extend_from_slice(params);
        Frame {
            transaction: request.transaction,
            protocol: request.protocol,
            register: request.register,
            body,
        }
    }

    /// Splits a reply frame's body into its state byte and parameters.
    pub fn parse(frame: &Frame) -> io::Result<Self> {
        let (&state, params) = frame.body.split_first().ok_or_else(|| {
            io::Error::new(io::ErrorKind::InvalidData, "a reply without its state byte")
        })?;
        Ok(Self { state, params: params.to_vec() })
    }
}

/// Little-endian f32 parameters.
pub fn f32s_to_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Reads `n` little-endian f32 values from the start of `bytes`.
pub fn f32s_from_bytes(bytes: &[u8], n: usize) -> io::Result<Vec<f32>> {
    if bytes.len() < 4 * n {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("expected {n} floats ({} bytes), got {} bytes", 4 * n, bytes.len()),
        ));
    }
    Ok(bytes
        .chunks_exact(4)
        .take(n)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// Ports of the report streams.
pub const REPORT_NORMAL_PORT: u16 = 30001;
pub const REPORT_RICH_PORT: u16 = 30002;
/// Lengths of the report frames the twin sends: the normal report up to the gravity direction, the
/// rich report up to the servo codes (the official SDK's fixed fields).
pub const REPORT_NORMAL_LEN: usize = 145;
pub const REPORT_RICH_LEN: usize = 245;

/// What a report frame carries (the fields the driver and the official SDK read).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Report {
    pub state: u8,
    pub mode: u8,
    pub cmdnum: u16,
    pub joints: [f32; 7],
    /// x, y, z (mm), roll, pitch, yaw (rad).
    pub pose: [f32; 6],
    /// Motors with their brake released / enabled, one bit per axis.
    pub brakes: u8,
    pub enabled: u8,
    pub error_code: u8,
    pub warn_code: u8,
}

impl Report {
    /// The normal report (port 30001): total length (u32 BE), state | mode << 4, command count
    /// (u16 BE), 7 joint angles, TCP pose, 7 joint torques, brake and enable bits, error and warning
    /// codes, TCP offset, TCP load, collision and teach sensitivity, gravity direction.
    pub fn encode_normal(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(REPORT_RICH_LEN);
        out.extend_from_slice(&(REPORT_NORMAL_LEN as u32).to_be_bytes());
        out.push((self.state & 0x0F) | (self.mode << 4));
        out.extend_from_slice(&self.cmdnum.to_be_bytes());
        out.extend(f32s_to_bytes(&self.joints));
        out.extend(f32s_to_bytes(&self.pose));
        out.extend(f32s_to_bytes(&[0.0; 7])); // torques
        out.extend_from_slice(&[self.brakes, self.enabled, self.error_code, self.warn_code]);
        out.extend(f32s_to_bytes(&[0.0; 6])); // TCP offset
        out.extend(f32s_to_bytes(&[0.0; 4])); // TCP load: mass, centre of mass
        out.extend_from_slice(&[3, 3]); // collision and teach sensitivity
        out.extend(f32s_to_bytes(&[0.0, 0.0, -1.0])); // gravity direction
        debug_assert_eq!(out.len(), REPORT_NORMAL_LEN);
        out
    }

    /// The rich report (port 30002): the normal report, then arm type and axes, ids, the TCP and
    /// joint motion limits, and the servo codes.
    pub fn encode_rich(&self) -> Vec<u8> {
        let mut out = self.encode_normal();
        out[..4].copy_from_slice(&(REPORT_RICH_LEN as u32).to_be_bytes());
        out.extend_from_slice(&[5, 7, 0, 0, 0, 0]); // arm type, axes, master, slave, motor ids
        out.extend_from_slice(&[0; 30]); // version text (unused)
                                         // TCP jerk, min/max acceleration (mm/s², mm/s³), min/max speed (mm/s).
        out.extend(f32s_to_bytes(&[10000.0, 1.0, 50000.0, 0.1, 1000.0]));
        // Joint jerk, min/max acceleration, min/max speed (rad).
        out.extend(f32s_to_bytes(&[20.0, 0.01, 20.0, 0.01, std::f32::consts::PI]));
        out.extend(f32s_to_bytes(&[2.3, 2.7])); // rotation jerk, max rotation acceleration
        out.extend_from_slice(&[0; 16]); // servo error codes
        debug_assert_eq!(out.len(), REPORT_RICH_LEN);
        out
    }

    /// Reads a normal or rich report frame (its normal part).
    pub fn parse(frame: &[u8]) -> io::Result<Self> {
        let bad = |reason: String| io::Error::new(io::ErrorKind::InvalidData, reason);
        if frame.len() < REPORT_NORMAL_LEN {
            return Err(bad(format!("a report frame of {} bytes is too short", frame.len())));
        }
        let length = u32::from_be_bytes([frame[0], frame[1], frame[2], frame[3]]) as usize;
        if length != frame.len() {
            return Err(bad(format!("a report frame says {length} bytes but has {}", frame.len())));
        }
        let joints = f32s_from_bytes(&frame[7..35], 7)?;
        let pose = f32s_from_bytes(&frame[35..59], 6)?;
        Ok(Self {
            state: frame[4] & 0x0F,
            mode: frame[4] >> 4,
            cmdnum: u16::from_be_bytes([frame[5], frame[6]]),
            joints: std::array::from_fn(|i| joints[i]),
            pose: std::array::from_fn(|i| pose[i]),
            brakes: frame[87],
            enabled: frame[88],
            error_code: frame[89],
            warn_code: frame[90],
        })
    }

    /// Reads one report frame from a report stream.
    pub fn read(reader: &mut impl Read) -> io::Result<Option<Self>> {
        let mut length = [0u8; 4];
        if !read_full_or_eof(reader, &mut length)? {
            return Ok(None);
        }
        let total = u32::from_be_bytes(length) as usize;
        if !(REPORT_NORMAL_LEN..=MAX_BODY).contains(&total) {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!(
                    "a report frame length {total} is outside {REPORT_NORMAL_LEN}..={MAX_BODY}"
                ),
            ));
        }
        let mut frame = vec![0u8; total];
        frame[..4].copy_from_slice(&length);
        reader.read_exact(&mut frame[4..])?;
        Self::parse(&frame).map(Some)
    }
}

/// The gripper's Modbus RTU requests, carried by register 124 (RS-485 pass-through) behind the tool
/// port's host id. The controller adds and checks the CRC on the RS-485 line: on this wire the
/// frames are slave, function, payload, without CRC.
pub mod gripper {
    /// Host id of the tool's RS-485 port (the first parameter of register 124).
    pub const HOST: u8 = 0x09;
    /// The gripper's RS-485 slave id.
    pub const SLAVE: u8 = 0x08;
    /// Holding registers of the xArm gripper.
    pub const REG_ERROR: u16 = 0x000F;
    pub const REG_ENABLE: u16 = 0x0100;
    pub const REG_MODE: u16 = 0x0101;
    pub const REG_SPEED: u16 = 0x0303;
    pub const REG_TARGET: u16 = 0x0700;
    pub const REG_POSITION: u16 = 0x0702;
    /// Modbus function codes.
    pub const READ_HOLDING: u8 = 0x03;
    pub const WRITE_MULTIPLE: u8 = 0x10;
    /// Positions run from 0 (closed) to 850 (open), in gripper units.
    pub const OPEN: i32 = 850;
    /// The tool port's baud rate index the gripper needs (2 Mbaud), read with register 128 and
    /// written with register 127 at address 0x0A0B / 0x1A0B.
    pub const BAUD_INDEX: i32 = 11;

    /// A request: slave, function, payload.
    pub fn pdu(function: u8, payload: &[u8]) -> Vec<u8> {
        let mut out = vec![SLAVE, function];
        out.extend_from_slice(payload);
        out
    }

    /// Write `values` (u16 each) to consecutive registers from `start`.
    pub fn write_registers(start: u16, values: &[u16]) -> Vec<u8> {
        let mut payload = Vec::new();
        payload.extend_from_slice(&start.to_be_bytes());
        payload.extend_from_slice(&(values.len() as u16).to_be_bytes());
        payload.push((2 * values.len()) as u8);
        for v in values {
            payload.extend_from_slice(&v.to_be_bytes());
        }
        pdu(WRITE_MULTIPLE, &payload)
    }

    /// Read `count` registers from `start`.
    pub fn read_registers(start: u16, count: u16) -> Vec<u8> {
        let mut payload = start.to_be_bytes().to_vec();
        payload.extend_from_slice(&count.to_be_bytes());
        pdu(READ_HOLDING, &payload)
    }

    /// A position as the two registers the gripper stores it in (high word first, i32).
    pub fn position_words(position: i32) -> [u16; 2] {
        let bits = position as u32;
        [(bits >> 16) as u16, bits as u16]
    }

    /// Checks a frame's slave; returns function and payload.
    pub fn parse(frame: &[u8]) -> Result<(u8, &[u8]), String> {
        match frame {
            [SLAVE, function, payload @ ..] => Ok((*function, payload)),
            [slave, _, ..] => {
                Err(format!("a gripper frame for slave {slave:#04x}, not {SLAVE:#04x}"))
            }
            _ => Err(format!("a gripper frame of {} bytes is too short", frame.len())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_round_trips_through_its_bytes() {
        let frame = Frame { transaction: 65535, protocol: 2, register: 21, body: vec![1, 2, 3] };
        let bytes = frame.encode();
        assert_eq!(&bytes[..7], &[0xFF, 0xFF, 0, 2, 0, 4, 21]);
        let back = Frame::read(&mut &bytes[..]).unwrap().unwrap();
        assert_eq!(back, frame);
        assert!(Frame::read(&mut &[][..]).unwrap().is_none());
        assert!(Frame::read(&mut &bytes[..5]).is_err());
    }

    #[test]
    fn oversized_or_empty_lengths_are_refused() {
        let mut bytes = vec![0, 1, 0, 2];
        bytes.extend_from_slice(&((MAX_BODY + 1) as u16).to_be_bytes());
        assert!(Frame::read(&mut &bytes[..]).unwrap_err().to_string().contains("outside"));
        assert!(Frame::read(&mut &[0u8, 1, 0, 2, 0, 0][..]).is_err());
    }

    #[test]
    fn gripper_requests_are_the_bytes_the_official_sdk_sends() {
        // `09 08 03 07 02 00 02` after the host id: read the position (2 registers).
        assert_eq!(gripper::read_registers(gripper::REG_POSITION, 2), [8, 3, 7, 2, 0, 2]);
        // `09 08 10 07 00 00 02 04 P3 P2 P1 P0`: write the target position.
        assert_eq!(
            gripper::write_registers(gripper::REG_TARGET, &gripper::position_words(400)),
            [8, 0x10, 7, 0, 0, 2, 4, 0, 0, 1, 0x90]
        );
        let (function, payload) = gripper::parse(&[8, 3, 4, 0, 0, 3, 0x52]).unwrap();
        assert_eq!((function, payload), (3, &[4, 0, 0, 3, 0x52][..]));
        assert!(gripper::parse(&[7, 3]).unwrap_err().contains("slave"));
    }

    #[test]
    fn report_frames_round_trip_at_the_sdk_lengths() {
        let report = Report {
            state: 2,
            mode: 1,
            cmdnum: 3,
            joints: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7],
            pose: [450.0, 20.0, 150.0, std::f32::consts::PI, 0.0, 0.0],
            brakes: 0xFF,
            enabled: 0xFF,
            error_code: 0,
            warn_code: 0,
        };
        let normal = report.encode_normal();
        assert_eq!(normal.len(), REPORT_NORMAL_LEN);
        assert_eq!(normal[4], 0x12);
        assert_eq!(Report::parse(&normal).unwrap(), report);
        let rich = report.encode_rich();
        assert_eq!(rich.len(), REPORT_RICH_LEN);
        assert_eq!(&rich[..4], &(REPORT_RICH_LEN as u32).to_be_bytes());
        assert_eq!(rich[146], 7, "seven axes");
        assert_eq!(Report::read(&mut &rich[..]).unwrap().unwrap(), report);
        assert!(Report::parse(&normal[..100]).is_err());
    }

    #[test]
    fn positions_split_into_two_words() {
        assert_eq!(gripper::position_words(850), [0, 850]);
        assert_eq!(gripper::position_words(-1), [0xFFFF, 0xFFFF]);
    }
}
