//! The task registry: task ids and how to make an env of each.

use crate::env::Env;
use fowm_proto::{EnvOptions, Error, ErrorCode};

/// Every registered task id.
pub fn task_ids() -> Vec<&'static str> {
    #[cfg(feature = "sim")]
    {
        let mut ids = vec!["xarm/reach", "xarm/push", "xarm/lift", "xarm/pick", "xarm/peg_in_box"];
        ids.extend(crate::sim::tasks::push::PushVariant::presets().into_iter().map(|(id, _)| id));
        ids
    }
    #[cfg(not(feature = "sim"))]
    {
        Vec::new()
    }
}

/// Makes an env of a registered task with the default options (state observations).
pub fn make(task: &str) -> Result<Box<dyn Env>, Error> {
    make_with(task, &EnvOptions::default())
}

/// Makes an env of a registered task with `options` (observations, action repeat, frame stack).
pub fn make_with(task: &str, options: &EnvOptions) -> Result<Box<dyn Env>, Error> {
    options.validate()?;
    #[cfg(feature = "sim")]
    {
        use crate::wrappers::{ActionRepeat, FrameStack};
        let mut xarm = make_xarm_with(task, options)?;
        xarm.sim_mut().expert_hold_steps = options.action_repeat;
        let mut env: Box<dyn Env> = Box::new(xarm);
        if options.action_repeat > 1 {
            env = Box::new(ActionRepeat::new(env, options.action_repeat));
        }
        if options.frame_stack > 1 {
            env = Box::new(FrameStack::new(env, options.frame_stack));
        }
        Ok(env)
    }
    #[cfg(not(feature = "sim"))]
    {
        Err(unknown_task(task))
    }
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
    use crate::sim::tasks::{lift::Lift, peg_in_box::PegInBox, push, reach::Reach, Task};
    let task: Box<dyn Task> = match task {
        "xarm/reach" => Box::new(Reach::new()),
        "xarm/push" => Box::new(push::Push::new("xarm/push", push::PushVariant::DEFAULT)),
        "xarm/lift" | "xarm/pick" => Box::new(Lift::new()),
        "xarm/peg_in_box" => Box::new(PegInBox::new()),
        other => match push::PushVariant::presets().into_iter().find(|(id, _)| *id == other) {
            Some((id, variant)) => Box::new(push::Push::new(id, variant)),
            None => return Err(unknown_task(other)),
        },
    };
    crate::sim::XarmEnv::with_observations(task, options.obs, options.image_size as usize)
}

fn unknown_task(task: &str) -> Error {
    Error::new(
        ErrorCode::UnknownTask,
        format!("unknown task {task:?}; registered tasks: {}", task_ids().join(", ")),
    )
}
