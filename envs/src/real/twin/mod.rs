//! The controller twin: the xArm controller's command port, its normal and rich report streams and
//! a side channel (camera, ground truth, arranging objects), served over TCP and backed by the
//! MuJoCo xArm scene ([`arm::TwinArm`]), so the driver, the adapter and the official SDK run
//! without hardware. Physics runs in real time (or `speed` times faster).

pub mod arm;
pub mod scene;

use crate::real::protocol::{
    f32s_from_bytes, f32s_to_bytes, gripper, register, state_bits, Frame, Reply, Report,
};
use crate::real::sidecar::{read_message, write_message, SideReply, SideRequest};
use arm::TwinArm;
use fowm_proto::Error;
pub use scene::TwinScene;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The version string the twin reports (register 1): axes, type, arm and control-box serials,
/// firmware version, in the controller's own format. Shorter than the 40-byte reply, so that it
/// ends with a NUL (the official SDK drops the last character otherwise).
pub const VERSION: &str = "7,7,XI1100TWIN01,AC1100TWIN01,v2.0.0";
/// Connections each port accepts at once.
pub const MAX_CONNECTIONS: usize = 8;

/// Where the twin listens and what it simulates.
#[derive(Clone, Debug)]
pub struct TwinConfig {
    pub host: String,
    pub command_port: u16,
    pub report_port: u16,
    pub rich_port: u16,
    pub side_port: u16,
    pub scene: TwinScene,
    /// Simulated seconds per wall-clock second.
    pub speed: f64,
    /// Seed of the first arrangement of the objects.
    pub seed: u64,
    /// Report frames per second on each report stream.
    pub report_hz: f64,
    /// The side channel's token (none: a fresh random one).
    pub side_token: Option<String>,
}

impl Default for TwinConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            command_port: 502,
            report_port: crate::real::protocol::REPORT_NORMAL_PORT,
            rich_port: crate::real::protocol::REPORT_RICH_PORT,
            side_port: crate::real::sidecar::DEFAULT_PORT,
            scene: TwinScene::Reach,
            speed: 1.0,
            seed: 0,
            report_hz: 10.0,
            side_token: None,
        }
    }
}

/// The open connections of every port, to close them when the twin stops.
#[derive(Default)]
struct Connections {
    next: u64,
    open: std::collections::HashMap<u64, TcpStream>,
}

/// A running twin; dropping it stops it.
pub struct Twin {
    arm: Arc<Mutex<TwinArm>>,
    stop: Arc<AtomicBool>,
    streams: Arc<Mutex<Connections>>,
    threads: Vec<JoinHandle<()>>,
    addresses: [SocketAddr; 4],
    side_token: Arc<str>,
}

/// The twin's mutable arm, recovering from a poisoned lock.
fn lock(arm: &Mutex<TwinArm>) -> std::sync::MutexGuard<'_, TwinArm> {
    arm.lock().unwrap_or_else(|p| p.into_inner())
}

impl Twin {
    /// Builds the scene, binds the four ports and starts serving.
    pub fn start(config: &TwinConfig) -> Result<Self, Error> {
        if !(config.speed.is_finite() && config.speed > 0.0 && config.speed <= 100.0) {
            return Err(Error::bad_request(format!(
                "twin speed {} must be in (0, 100]",
                config.speed
            )));
        }
        let arm = Arc::new(Mutex::new(TwinArm::new(config.scene, config.seed)?));
        let side_token: Arc<str> = match &config.side_token {
            Some(token) if token.len() < crate::real::sidecar::MIN_TOKEN_LEN => {
                return Err(Error::bad_request(format!(
                    "the side channel's token needs {} characters or more",
                    crate::real::sidecar::MIN_TOKEN_LEN
                )))
            }
            Some(token) => token.as_str().into(),
            None => fowm_proto::EnvId::random().to_string().into(),
        };
        let bind = |host: &str, port: u16, what: &str| {
            TcpListener::bind((host, port)).map_err(|e| {
                Error::bad_request(format!("cannot listen for {what} on {host}:{port}: {e}"))
            })
        };
        let host = config.host.as_str();
        let listeners = [
            bind(host, config.command_port, "commands")?,
            bind(host, config.report_port, "the normal report")?,
            bind(host, config.rich_port, "the rich report")?,
            // Ground truth and fault injection: for local processes with the token only.
            bind("127.0.0.1", config.side_port, "the side channel")?,
        ];
        let mut addresses = Vec::new();
        for listener in &listeners {
            addresses.push(listener.local_addr().map_err(|e| Error::internal(e.to_string()))?);
            listener.set_nonblocking(true).map_err(|e| Error::internal(e.to_string()))?;
        }
        let stop = Arc::new(AtomicBool::new(false));
        let streams = Arc::new(Mutex::new(Connections::default()));
        let mut threads = Vec::new();
        {
            let (arm, stop, speed) = (arm.clone(), stop.clone(), config.speed);
            threads.push(std::thread::spawn(move || run_physics(&arm, &stop, speed)));
        }
        let period = Duration::from_secs_f64(1.0 / config.report_hz.clamp(1.0, 200.0));
        for (kind, listener) in listeners.into_iter().enumerate() {
            let (arm, stop, streams) = (arm.clone(), stop.clone(), streams.clone());
            let token = side_token.clone();
            threads.push(std::thread::spawn(move || {
                accept(listener, &stop, &streams, move |stream| match kind {
                    0 => serve_commands(stream, &arm),
                    1 => serve_reports(stream, &arm, period, false),
                    2 => serve_reports(stream, &arm, period, true),
                    _ => serve_side(stream, &arm, &token),
                })
            }));
        }
        let addresses = [addresses[0], addresses[1], addresses[2], addresses[3]];
        Ok(Self { arm, stop, streams, threads, addresses, side_token })
    }

    /// The token a side-channel connection must greet with.
    pub fn side_token(&self) -> &str {
        &self.side_token
    }

    /// The command port's address (the controller address clients connect to).
    pub fn command_address(&self) -> SocketAddr {
        self.addresses[0]
    }

    pub fn report_address(&self) -> SocketAddr {
        self.addresses[1]
    }

    pub fn rich_report_address(&self) -> SocketAddr {
        self.addresses[2]
    }

    pub fn side_address(&self) -> SocketAddr {
        self.addresses[3]
    }

    /// Runs `f` on the simulated arm (tests inspect or disturb it).
    pub fn with_arm<T>(&self, f: impl FnOnce(&mut TwinArm) -> T) -> T {
        f(&mut lock(&self.arm))
    }

    /// Stops serving: closes every connection and joins the threads.
    pub fn shutdown(mut self) {
        self.stop_all();
    }

    fn stop_all(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for (_, stream) in self.streams.lock().unwrap_or_else(|p| p.into_inner()).open.drain() {
            let _ = stream.shutdown(Shutdown::Both);
        }
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}

impl Drop for Twin {
    fn drop(&mut self) {
        self.stop_all();
    }
}

/// Advances the physics in step with the wall clock (times `speed`), in slices of at most 50 ms.
fn run_physics(arm: &Mutex<TwinArm>, stop: &AtomicBool, speed: f64) {
    let mut last = Instant::now();
    while !stop.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(4));
        let now = Instant::now();
        let seconds = ((now - last).as_secs_f64() * speed).min(0.05 * speed.max(1.0));
        last = now;
        lock(arm).advance(seconds);
    }
}

/// Accepts connections until stopped, each served on its own thread, at most
/// [`MAX_CONNECTIONS`] at once (more are closed at once); a connection is closed when its
/// serving ends (a client gone, a malformed frame) or the twin stops.
fn accept(
    listener: TcpListener,
    stop: &Arc<AtomicBool>,
    streams: &Arc<Mutex<Connections>>,
    serve: impl Fn(TcpStream) + Send + Sync + Clone + 'static,
) {
    let open = Arc::new(AtomicUsize::new(0));
    while !stop.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((stream, _)) => {
                if open.load(Ordering::SeqCst) >= MAX_CONNECTIONS
                    || stream.set_nonblocking(false).is_err()
                {
                    let _ = stream.shutdown(Shutdown::Both);
                    continue;
                }
                let _ = stream.set_nodelay(true);
                let Ok(clone) = stream.try_clone() else { continue };
                let id = {
                    let mut all = streams.lock().unwrap_or_else(|p| p.into_inner());
                    all.next += 1;
                    let id = all.next;
                    all.open.insert(id, clone);
                    id
                };
                open.fetch_add(1, Ordering::SeqCst);
                let (serve, open, streams) = (serve.clone(), open.clone(), streams.clone());
                std::thread::spawn(move || {
                    serve(stream);
                    let closed = streams.lock().unwrap_or_else(|p| p.into_inner()).open.remove(&id);
                    if let Some(stream) = closed {
                        let _ = stream.shutdown(Shutdown::Both);
                    }
                    open.fetch_sub(1, Ordering::SeqCst);
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(10));
            }
            Err(_) => std::thread::sleep(Duration::from_millis(10)),
        }
    }
}

/// Answers command frames until the client disconnects or sends a malformed frame.
fn serve_commands(stream: TcpStream, arm: &Mutex<TwinArm>) {
    let Ok(mut writer) = stream.try_clone() else { return };
    let mut reader = std::io::BufReader::new(stream);
    while let Ok(Some(request)) = Frame::read(&mut reader) {
        let reply = answer(&request, &mut lock(arm));
        if reply.write(&mut writer).is_err() {
            break;
        }
    }
}

/// The reply to one command frame.
fn answer(request: &Frame, arm: &mut TwinArm) -> Frame {
    let params = &request.body;
    let mut invalid = false;
    let reply: Vec<u8> = match request.register {
        register::GET_VERSION => padded(VERSION, 40),
        register::GET_ROBOT_SN => padded("XI1100TWIN01", 40),
        register::MOTION_ENABLE => {
            match params.as_slice() {
                [_, on, ..] => arm.motion_enable(*on != 0),
                _ => invalid = true,
            }
            vec![]
        }
        register::SET_STATE => {
            invalid = !params.first().is_some_and(|&s| arm.set_state(s));
            vec![]
        }
        register::GET_STATE => vec![arm.state()],
        register::GET_CMDNUM => arm.cmdnum().to_be_bytes().to_vec(),
        register::GET_ERROR => vec![arm.error_code, arm.warn_code],
        register::CLEAN_ERROR => {
            arm.clean_error();
            vec![]
        }
        register::CLEAN_WARN => {
            arm.warn_code = 0;
            vec![]
        }
        register::SET_BRAKE | register::SYSTEM_CONTROL => vec![],
        register::SET_MODE => {
            invalid = !params.first().is_some_and(|&m| arm.set_mode(m));
            vec![]
        }
        register::MOVE_LINE | register::SERVO_CARTESIAN => {
            match f32s_from_bytes(params, 7) {
                // A coordinate sent as a non-finite value keeps its current value (the SDK sends
                // +inf for coordinates left out); the speed must be a number.
                Ok(v) if v[6].is_finite() => {
                    let now = arm.tcp_pose();
                    let tcp: [f32; 3] =
                        std::array::from_fn(|i| if v[i].is_finite() { v[i] } else { now[i] });
                    if request.register == register::MOVE_LINE {
                        arm.move_line(tcp, v[6]);
                    } else {
                        arm.servo(tcp);
                    }
                }
                _ => invalid = true,
            }
            vec![]
        }
        register::GET_TCP_POSE => f32s_to_bytes(&arm.tcp_pose()),
        register::GET_JOINT_POS => f32s_to_bytes(&arm.joints()),
        register::TGPIO_READ => gripper::BAUD_INDEX.to_be_bytes().to_vec(),
        register::TGPIO_WRITE | register::SET_FEEDBACK_TYPE | register::FEEDBACK_CHECK => vec![],
        register::TGPIO_COM => match gripper_reply(params, arm) {
            Some(reply) => reply,
            None => {
                invalid = true;
                vec![]
            }
        },
        _ => {
            invalid = true;
            vec![]
        }
    };
    let mut state = 0;
    if arm.error_code != 0 {
        state |= state_bits::ERROR;
    }
    if arm.warn_code != 0 {
        state |= state_bits::WARNING;
    }
    if !arm.ready() {
        state |= state_bits::NOT_READY;
    }
    if invalid {
        state |= state_bits::INVALID;
    }
    Reply::frame(request, state, &reply)
}

/// `text` NUL-padded to `len` bytes.
fn padded(text: &str, len: usize) -> Vec<u8> {
    debug_assert!(text.len() < len, "{text:?} leaves no room for its NUL");
    let mut out = text.as_bytes().to_vec();
    out.resize(len, 0);
    out
}

/// The gripper's answer to an RS-485 pass-through request: host id, then the gripper's reply, at
/// the exact lengths the official SDK decodes.
fn gripper_reply(params: &[u8], arm: &mut TwinArm) -> Option<Vec<u8>> {
    let (&host, pdu) = params.split_first()?;
    let (function, payload) = gripper::parse(pdu).ok()?;
    let word = |i: usize| payload.get(i..i + 2).map(|b| u16::from_be_bytes([b[0], b[1]]));
    let reply = match function {
        gripper::WRITE_MULTIPLE => {
            let (start, count) = (word(0)?, word(2)?);
            let words: Vec<u16> = payload
                .get(5..)?
                .chunks_exact(2)
                .map(|c| u16::from_be_bytes([c[0], c[1]]))
                .collect();
            match (start, words.as_slice()) {
                (gripper::REG_ENABLE, [on, ..]) => arm.gripper_enable(*on != 0),
                (gripper::REG_TARGET, [high, low, ..]) => {
                    arm.gripper_set_target(((*high as u32) << 16 | *low as u32) as i32)
                }
                _ => {} // mode, speed and other settings: accepted
            }
            let mut echo = start.to_be_bytes().to_vec();
            echo.extend_from_slice(&count.to_be_bytes());
            gripper::pdu(gripper::WRITE_MULTIPLE, &echo)
        }
        gripper::READ_HOLDING => {
            let (start, count) = (word(0)?, word(2)?.clamp(1, 16));
            let mut words = vec![0u16; count as usize];
            if start == gripper::REG_POSITION && count >= 2 {
                words[..2].copy_from_slice(&gripper::position_words(arm.gripper_position()));
            }
            let mut data = vec![(2 * count) as u8];
            words.iter().for_each(|w| data.extend_from_slice(&w.to_be_bytes()));
            gripper::pdu(gripper::READ_HOLDING, &data)
        }
        _ => return None,
    };
    let mut out = vec![host];
    out.extend(reply);
    Some(out)
}

/// Sends a report frame every `period` until the client goes away.
fn serve_reports(mut stream: TcpStream, arm: &Mutex<TwinArm>, period: Duration, rich: bool) {
    use std::io::Write;
    loop {
        let report = {
            let arm = lock(arm);
            let enabled =
                if arm.ready() || arm.state() != crate::real::protocol::robot_state::STOPPING {
                    0xFF
                } else {
                    0
                };
            Report {
                state: arm.state(),
                mode: arm.mode(),
                cmdnum: arm.cmdnum(),
                joints: arm.joints(),
                pose: arm.tcp_pose(),
                brakes: enabled,
                enabled,
                error_code: arm.error_code,
                warn_code: arm.warn_code,
            }
        };
        let bytes = if rich { report.encode_rich() } else { report.encode_normal() };
        if stream.write_all(&bytes).is_err() {
            return;
        }
        std::thread::sleep(period);
    }
}

/// Whether two tokens are equal, in time that does not depend on where they differ.
fn same_token(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}

/// Answers side-channel requests until the client disconnects; a connection that does not open
/// with the right token is answered with an error and closed.
fn serve_side(mut stream: TcpStream, arm: &Mutex<TwinArm>, token: &str) {
    let greeted = matches!(
        read_message::<SideRequest>(&mut stream),
        Ok(Some(SideRequest::Hello { token: given })) if same_token(&given, token)
    );
    if !greeted {
        let refusal = "the side channel's first request must be hello with the twin's token";
        let _ = write_message(&mut stream, &SideReply::Error { message: refusal.into() });
        return;
    }
    if write_message(&mut stream, &SideReply::Welcome).is_err() {
        return;
    }
    while let Ok(Some(request)) = read_message::<SideRequest>(&mut stream) {
        let reply = match request {
            SideRequest::Hello { .. } => SideReply::Welcome,
            SideRequest::Frame { size } => {
                // Render outside the arm's lock: copy the state first.
                let frame = lock(arm).frame(size as usize);
                match frame {
                    Ok(rgb) => SideReply::Frame { size, rgb },
                    Err(e) => SideReply::Error { message: e.message },
                }
            }
            SideRequest::Truth => SideReply::Truth(lock(arm).truth()),
            SideRequest::Arrange { seed } => match lock(arm).arrange(seed) {
                Ok(()) => SideReply::Arranged,
                Err(e) => SideReply::Error { message: e.message },
            },
            SideRequest::Fault { error_code } => {
                lock(arm).fault(error_code);
                SideReply::Arranged
            }
        };
        if write_message(&mut stream, &reply).is_err() {
            return;
        }
    }
}
