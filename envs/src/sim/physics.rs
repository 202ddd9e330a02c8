//! Stepping MuJoCo so that its failures reach the caller: a diverged state ends the episode with a
//! `simulation_unstable` error, and a MuJoCo error is a Rust panic in the thread that hit it.
//!
//! MuJoCo resets a state with a NaN, infinite or huge value itself and only counts a warning in
//! `mjData.warning`; [`step_checked`] reads those counters after each step. A MuJoCo error
//! (`mju_error`) calls the log handler, which must not return; by default it ends the process. The
//! handler installed here panics instead. The panic unwinds through MuJoCo's C frames (the library
//! ships unwind tables, as the C++ exceptions of its own compiler need) back to Rust, so it must
//! enter MuJoCo through an `extern "C-unwind"` import: [`step`] and [`forward`] are those; MuJoCo
//! calls through mujoco-rs's `extern "C"` imports may not unwind (undefined behaviour). The data
//! that hit an error is left mid-step: drop it (the server marks that env crashed).

use fowm_proto::{Error, ErrorCode};
use mujoco_rs::mujoco_c::{mjData, mjModel};
use mujoco_rs::prelude::{MjData, MjLogMessage, MjModel, MjtLogLevel, MjtWarning};
use std::ffi::{c_char, c_int, CStr};
use std::sync::{Arc, Once, OnceLock};

type LogHandler = unsafe extern "C-unwind" fn(*const MjLogMessage);

unsafe extern "C-unwind" {
    fn mj_step(m: *const mjModel, d: *mut mjData);
    fn mj_forward(m: *const mjModel, d: *mut mjData);
}

unsafe extern "C" {
    fn mju_setLogHandler(handler: Option<LogHandler>) -> Option<LogHandler>;
    fn mju_warningText(warning: c_int, info: usize) -> *const c_char;
}

/// The warnings that mean the physics diverged.
const UNSTABLE: [MjtWarning; 4] = [
    MjtWarning::mjWARN_BADQPOS,
    MjtWarning::mjWARN_BADQVEL,
    MjtWarning::mjWARN_BADQACC,
    MjtWarning::mjWARN_BADCTRL,
];

/// The handler that was active before [`install_error_handler`]; it gets every other message.
static PREVIOUS_HANDLER: OnceLock<Option<LogHandler>> = OnceLock::new();

/// Makes a MuJoCo error panic with MuJoCo's message instead of ending the process (once per
/// process; later calls do nothing). Other messages go to the handler that was active before.
/// A later `mju_setLogHandler` (mujoco-rs's `install_logging_hook`, `set_log_handler`) replaces it.
pub fn install_error_handler() {
    static INSTALLED: Once = Once::new();
    INSTALLED.call_once(|| {
        // SAFETY: `on_message` is a valid handler for the whole program; MuJoCo stores the pointer.
        let previous = unsafe { mju_setLogHandler(Some(on_message)) };
        PREVIOUS_HANDLER.get_or_init(|| previous);
    });
}

unsafe extern "C-unwind" fn on_message(message: *const MjLogMessage) {
    // SAFETY: MuJoCo passes a valid message that outlives the call.
    let message = unsafe { &*message };
    if message.level() == MjtLogLevel::mjLOG_ERROR {
        match message.body() {
            Some(body) => panic!("MuJoCo error: {}\n{body}", message.subject()),
            None => panic!("MuJoCo error: {}", message.subject()),
        }
    }
    if let Some(previous) = PREVIOUS_HANDLER.get().copied().flatten() {
        // SAFETY: the handler MuJoCo had active, called as MuJoCo would.
        unsafe { previous(message) }
    }
}

/// One `mj_step`; a MuJoCo error in it panics (see the module doc).
pub fn step(data: &mut MjData<Arc<MjModel>>) {
    let m: *const mjModel = data.model().ffi();
    // SAFETY: both pointers are valid for the call; mj_step upholds mjData's invariants.
    unsafe { mj_step(m, data.ffi_mut()) }
}

/// One `mj_forward`; a MuJoCo error in it panics (see the module doc).
pub fn forward(data: &mut MjData<Arc<MjModel>>) {
    let m: *const mjModel = data.model().ffi();
    // SAFETY: as in `step`.
    unsafe { mj_forward(m, data.ffi_mut()) }
}

/// Runs `steps` physics steps, stopping at the first in which MuJoCo flags a bad state or control
/// (and resets the state itself): that, or a non-finite state at the end, is a
/// `simulation_unstable` error naming the warnings and the sim time.
pub fn step_checked(data: &mut MjData<Arc<MjModel>>, steps: usize) -> Result<(), Error> {
    for _ in 0..steps {
        let time = data.time();
        let before = UNSTABLE.map(|w| data.warning()[w as usize].number);
        step(data);
        let warned: Vec<String> = UNSTABLE
            .iter()
            .zip(before)
            .filter(|&(&w, n)| data.warning()[w as usize].number != n)
            .map(|(&w, _)| warning_text(w, data.warning()[w as usize].lastinfo))
            .collect();
        if !warned.is_empty() {
            return Err(unstable(time, &format!("MuJoCo warned: {}", warned.join(" "))));
        }
    }
    if !data.qpos().iter().chain(data.qvel()).all(|x| x.is_finite()) {
        return Err(unstable(data.time(), "the state is not finite"));
    }
    Ok(())
}

fn unstable(time: f64, what: &str) -> Error {
    Error::new(
        ErrorCode::SimulationUnstable,
        format!(
            "the physics diverged at t = {time:.3} s ({what}); the episode is over: call reset"
        ),
    )
}

fn warning_text(warning: MjtWarning, info: c_int) -> String {
    // SAFETY: MuJoCo returns a NUL-terminated string in a thread-local buffer, copied at once.
    unsafe { CStr::from_ptr(mju_warningText(warning as c_int, info.max(0) as usize)) }
        .to_string_lossy()
        .into_owned()
}
