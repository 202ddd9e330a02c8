//! The task registry: task ids and how to make an env of each.
//!
//! [`registered`] is the one table of tasks; [`task_ids`] lists its ids and the `make` functions
//! look ids up in it.

use crate::env::Env;
use fowm_proto::{EnvOptions, Error, ErrorCode};

/// One registered task: its id and how to make the task of that id.
#[cfg(feature = "sim")]
#[derive(Clone, Copy, Debug)]
struct Registered {
    id: &'static str,
    make: MakeTask,
}

/// How a registered task is made.
#[cfg(feature = "sim")]
#[derive(Clone, Copy, Debug)]
enum MakeTask {
    Reach,
    Lift,
    PegInBox,
    /// Push with this variant (object × condition).
    Push(crate::sim::tasks::push::PushVariant),
    /// The D4RL hopper (not an xArm task).
    Hopper,
    /// The D4RL AntMaze, medium maze (not an xArm task).
    AntMaze,
}

#[cfg(feature = "sim")]
impl MakeTask {
    /// The xArm task of this kind; `None` for the tasks of other robots.
    fn xarm_task(self, id: &'static str) -> Option<Box<dyn crate::sim::Task>> {
        use crate::sim::tasks::{lift::Lift, peg_in_box::PegInBox, push::Push, reach::Reach};
        Some(match self {
            Self::Reach => Box::new(Reach::new()),
            Self::Lift => Box::new(Lift::new()),
            Self::PegInBox => Box::new(PegInBox::new()),
            Self::Push(variant) => Box::new(Push::new(id, variant)),
            Self::Hopper | Self::AntMaze => return None,
        })
    }

    /// Env steps per episode with the default options.
    fn episode_steps(self) -> u32 {
        match self {
            Self::Hopper => crate::d4rl::hopper::EPISODE_STEPS,
            Self::AntMaze => crate::d4rl::antmaze::EPISODE_STEPS,
            _ => crate::sim::EPISODE_STEPS,
        }
    }
}

/// The registered tasks, in the order [`task_ids`] lists them: the base xArm tasks (with
/// `xarm/pick` an alias of `xarm/lift`), the nine push presets, then the D4RL tasks.
#[cfg(feature = "sim")]
fn registered() -> Vec<Registered> {
    use crate::sim::tasks::push::PushVariant;
    let base = [
        ("xarm/reach", MakeTask::Reach),
        ("xarm/push", MakeTask::Push(PushVariant::DEFAULT)),
        ("xarm/lift", MakeTask::Lift),
        ("xarm/pick", MakeTask::Lift),
        ("xarm/peg_in_box", MakeTask::PegInBox),
    ];
    let presets =
        PushVariant::presets().into_iter().map(|(id, variant)| (id, MakeTask::Push(variant)));
    let d4rl = [
        (crate::d4rl::hopper::TASK, MakeTask::Hopper),
        (crate::d4rl::antmaze::TASK, MakeTask::AntMaze),
    ];
    base.into_iter().chain(presets).chain(d4rl).map(|(id, make)| Registered { id, make }).collect()
}

#[cfg(feature = "sim")]
fn registered_task(task: &str) -> Result<Registered, Error> {
    registered().into_iter().find(|r| r.id == task).ok_or_else(|| unknown_task(task))
}

/// Env steps per episode of a registered task with the default options (the registration's
/// time limit in gymnasium).
pub fn episode_steps(task: &str) -> Result<u32, Error> {
    #[cfg(feature = "real")]
    if crate::real::env::task_kind(task).is_some() {
        return Ok(crate::real::RobotConfig::default().episode_steps);
    }
    #[cfg(feature = "sim")]
    {
        Ok(registered_task(task)?.make.episode_steps())
    }
    #[cfg(not(feature = "sim"))]
    {
        Err(unknown_task(task))
    }
}

/// Every registered task id: the simulated tasks (feature `sim`), then the real ones (`real`).
pub fn task_ids() -> Vec<&'static str> {
    #[allow(unused_mut)]
    let mut ids: Vec<&'static str> = Vec::new();
    #[cfg(feature = "sim")]
    ids.extend(registered().into_iter().map(|r| r.id));
    #[cfg(feature = "real")]
    ids.extend([crate::real::env::REACH, crate::real::env::PICK]);
    ids
}

/// Makes an env of a registered task with the default options (state observations).
pub fn make(task: &str) -> Result<Box<dyn Env>, Error> {
    make_with(task, &EnvOptions::default())
}

/// Makes an env of a registered task with `options` (observations, action repeat, frame stack).
pub fn make_with(task: &str, options: &EnvOptions) -> Result<Box<dyn Env>, Error> {
    options.validate()?;
    let env = make_unwrapped(task, options)?;
    Ok(wrap(env, options))
}

/// The env of `task` before action repeat and frame stacking.
fn make_unwrapped(task: &str, options: &EnvOptions) -> Result<Box<dyn Env>, Error> {
    #[cfg(feature = "real")]
    if crate::real::env::task_kind(task).is_some() {
        return Ok(Box::new(crate::real::RealXarmEnv::new(task, options)?));
    }
    if !options.robot.is_empty() {
        return Err(Error::bad_request(format!(
            "robot options apply to the real tasks only, not to {task:?}"
        )));
    }
    #[cfg(feature = "sim")]
    {
        match registered_task(task)?.make {
            MakeTask::Hopper => return Ok(Box::new(crate::d4rl::HopperEnv::new(options.obs)?)),
            MakeTask::AntMaze => return Ok(Box::new(crate::d4rl::AntMazeEnv::new(options.obs)?)),
            _ => {}
        }
        let mut xarm = make_xarm_with(task, options)?;
        xarm.sim_mut().expert_hold_steps = options.action_repeat;
        Ok(Box::new(xarm))
    }
    #[cfg(not(feature = "sim"))]
    {
        Err(unknown_task(task))
    }
}

/// `env` with the action repeat and frame stacking that `options` ask for.
fn wrap(mut env: Box<dyn Env>, options: &EnvOptions) -> Box<dyn Env> {
    use crate::wrappers::{ActionRepeat, FrameStack};
    if options.action_repeat > 1 {
        env = Box::new(ActionRepeat::new(env, options.action_repeat));
    }
    if options.frame_stack > 1 {
        env = Box::new(FrameStack::new(env, options.frame_stack));
    }
    env
}

/// Makes a simulated xArm env of a registered task observing its state vector (with access to its
/// simulation and expert).
#[cfg(feature = "sim")]
pub fn make_xarm(task: &str) -> Result<crate::sim::XarmEnv, Error> {
    make_xarm_with(task, &EnvOptions::default())
}

/// As [`make_xarm`], observing as `options` say (action repeat and frame stack are not applied).
#[cfg(feature = "sim")]
pub fn make_xarm_with(task: &str, options: &EnvOptions) -> Result<crate::sim::XarmEnv, Error> {
    let registered = registered_task(task)?;
    let xarm_task = registered
        .make
        .xarm_task(registered.id)
        .ok_or_else(|| Error::bad_request(format!("{task} is not an xArm task")))?;
    crate::sim::XarmEnv::with_observations(xarm_task, options.obs, options.image_size as usize)
}

fn unknown_task(task: &str) -> Error {
    Error::new(
        ErrorCode::UnknownTask,
        format!("unknown task {task:?}; registered tasks: {}", task_ids().join(", ")),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_tasks_are_refused_with_the_registered_ids() {
        let err = make("xarm/fly").err().expect("xarm/fly is not registered");
        assert_eq!(err.code, ErrorCode::UnknownTask);
        let expected =
            format!("unknown task \"xarm/fly\"; registered tasks: {}", task_ids().join(", "));
        assert_eq!(err.message, expected);
    }

    #[cfg(feature = "sim")]
    #[test]
    fn the_table_lists_each_id_once_in_order() {
        let ids = task_ids();
        assert_eq!(
            ids[..5],
            ["xarm/reach", "xarm/push", "xarm/lift", "xarm/pick", "xarm/peg_in_box"]
        );
        let presets: Vec<_> =
            crate::sim::tasks::push::PushVariant::presets().into_iter().map(|(id, _)| id).collect();
        assert_eq!(ids[5..5 + presets.len()], presets[..]);
        let mut unique = ids.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), ids.len(), "{ids:?}");
    }
}
