//! The `Env` trait: the one interface for in-process and remote environments (gymnasium semantics).

use fowm_proto::{Array, BoxSpace, EnvSpec, Error, ResetOutcome, StepOutcome};

/// An environment instance, stepped one action at a time.
///
/// Semantics follow gymnasium: `reset` starts an episode (reseeding the env's generator when a seed
/// is given, continuing its stream otherwise); `step` applies an action and reports the reward,
/// whether the episode terminated or was truncated, and info (`is_success` among it). Stepping with
/// no episode in progress is an `episode_over` error.
pub trait Env: Send {
    /// What this env observes and accepts.
    fn spec(&self) -> &EnvSpec;

    /// Starts a new episode.
    fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error>;

    /// Applies one action (of the action space's length; values outside its bounds are clipped).
    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error>;

    /// The least and greatest reward one step can give (a step of this env: with an action repeat,
    /// the sum of its repeats). Unbounded unless the env says.
    fn reward_range(&self) -> (f64, f64) {
        (f64::NEG_INFINITY, f64::INFINITY)
    }

    /// The task's scripted expert action in the current state (a controller on privileged state),
    /// for collecting demonstrations. Envs without an expert answer `bad_request`.
    fn expert_action(&mut self) -> Result<Vec<f32>, Error> {
        Err(Error::bad_request("this env has no scripted expert"))
    }

    /// The camera image of the current state, `size`×`size` uint8 RGB, channels first (3×S×S).
    /// Envs without a camera answer `bad_request`.
    fn render(&mut self, size: u32) -> Result<Array, Error> {
        let _ = size;
        Err(Error::bad_request("this env has no camera to render"))
    }

    /// Stops a robot's arm at once and ends the episode (reset runs it again). Envs without an
    /// actuator answer `bad_request`.
    fn emergency_stop(&mut self) -> Result<(), Error> {
        Err(Error::bad_request("this env has no arm to stop"))
    }

    /// Releases what the env holds (a remote instance, a robot connection). Idempotent.
    fn close(&mut self) -> Result<(), Error> {
        Ok(())
    }
}

// `Box<E>` is an `Env` through the blanket impl over `crate::wrappers::Wrapper` (a box is the
// wrapper that changes nothing), which forwards every method above: a method added here needs its
// forward there too.

/// Checks an action against a Box action space and returns it clipped to the bounds.
///
/// Errors (`invalid_action`) name what is wrong: a wrong length, or a NaN or infinite element.
pub fn clip_action(space: &BoxSpace, action: &[f32]) -> Result<Vec<f32>, Error> {
    let expected = space.element_count();
    if action.len() != expected {
        return Err(Error::invalid_action(format!(
            "action has {} elements, the action space {:?} needs {expected}",
            action.len(),
            space.shape
        )));
    }
    action
        .iter()
        .enumerate()
        .map(|(i, &a)| {
            if !a.is_finite() {
                return Err(Error::invalid_action(format!(
                    "action element {i} is {a}, not a finite number"
                )));
            }
            let (lo, hi) = space.bounds(i);
            Ok((a as f64).clamp(lo, hi) as f32)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use fowm_proto::{DType, ErrorCode};

    #[test]
    fn actions_are_checked_and_clipped() {
        let space = BoxSpace::uniform(DType::Float32, vec![3], -1.0, 1.0);
        assert_eq!(clip_action(&space, &[0.5, 2.0, -3.0]).unwrap(), vec![0.5, 1.0, -1.0]);
        let err = clip_action(&space, &[0.0; 4]).unwrap_err();
        assert_eq!(err.code, ErrorCode::InvalidAction);
        assert!(err.message.contains("4 elements"), "{}", err.message);
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let err = clip_action(&space, &[0.0, bad, 0.0]).unwrap_err();
            assert!(err.message.contains("element 1"), "{}", err.message);
        }
    }
}
