//! The task registry: task ids and how to make an env of each.

use crate::env::Env;
use fowm_proto::{Error, ErrorCode};

/// Every registered task id.
pub fn task_ids() -> Vec<&'static str> {
    #[cfg(feature = "sim")]
    {
        vec!["xarm/reach"]
    }
    #[cfg(not(feature = "sim"))]
    {
        Vec::new()
    }
}

/// Makes an env of a registered task.
pub fn make(task: &str) -> Result<Box<dyn Env>, Error> {
    #[cfg(feature = "sim")]
    if task == "xarm/reach" {
        return Ok(Box::new(crate::sim::XarmEnv::new(Box::new(crate::sim::tasks::reach::Reach::new()))?));
    }
    Err(Error::new(
        ErrorCode::UnknownTask,
        format!("unknown task {task:?}; registered tasks: {}", task_ids().join(", ")),
    ))
}
