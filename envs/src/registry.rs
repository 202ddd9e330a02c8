//! The task registry: task ids and how to make an env of each.

use crate::env::Env;
use fowm_proto::{Error, ErrorCode};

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

/// Makes an env of a registered task.
pub fn make(task: &str) -> Result<Box<dyn Env>, Error> {
    #[cfg(feature = "sim")]
    {
        Ok(Box::new(make_xarm(task)?))
    }
    #[cfg(not(feature = "sim"))]
    {
        Err(unknown_task(task))
    }
}

/// Makes a simulated xArm env of a registered task (with access to its simulation and expert).
#[cfg(feature = "sim")]
pub fn make_xarm(task: &str) -> Result<crate::sim::XarmEnv, Error> {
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
    crate::sim::XarmEnv::new(task)
}

fn unknown_task(task: &str) -> Error {
    Error::new(ErrorCode::UnknownTask, format!("unknown task {task:?}; registered tasks: {}", task_ids().join(", ")))
}
