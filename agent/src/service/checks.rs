//! What the agent service takes from its callers: values, not only names and shapes. Observations,
//! actions and rewards must be finite and inside the task's declared bounds, and an episode may
//! not outlast the task's length, so that no caller can poison the model or grow its memory.

use fowm_lab::config::Config;
use fowm_lab::run::RunInfo;
use fowm_proto::{Array, Error, Observation, Space};

/// The longest episode of a task whose length the service cannot learn (the robot config's own
/// upper limit).
pub const MAX_EPISODE_STEPS: u32 = 10_000;

/// A task's declared bounds, as the agent service checks them.
#[derive(Clone, Debug)]
pub struct TaskBounds {
    /// The observation space (none: each field only finite).
    observation: Option<Space>,
    /// Per-dimension action bounds.
    action: Vec<(f64, f64)>,
    /// The least and greatest reward of one of the agent's steps (its action repeat included).
    reward: (f64, f64),
    /// Agent steps per episode at most.
    pub max_episode_steps: u32,
}

impl TaskBounds {
    /// The bounds of the run's task with the run's options: a simulated task's own (from an env
    /// made here); a real task's (actions in [-1, 1], rewards in [0, 1], observations finite);
    /// for a task this build cannot make, finite values and actions in [-1, 1].
    pub fn for_run(info: &RunInfo, config: &Config) -> Self {
        let unit_actions = vec![(-1.0, 1.0); info.action_dim as usize];
        if info.task.starts_with("real/") {
            return Self {
                observation: None,
                action: unit_actions,
                reward: (0.0, 1.0),
                max_episode_steps: MAX_EPISODE_STEPS,
            };
        }
        match fowm_envs::make_with(&info.task, &info.env_options(config)) {
            Ok(env) => {
                let spec = env.spec();
                let action = match spec.action_space.as_box() {
                    Some(space) => (0..space.element_count()).map(|i| space.bounds(i)).collect(),
                    None => unit_actions,
                };
                Self {
                    observation: Some(spec.observation_space.clone()),
                    action,
                    reward: env.reward_range(),
                    max_episode_steps: spec.max_episode_steps,
                }
            }
            Err(e) => {
                tracing::warn!(task = info.task, "checking values for finiteness only: {e}");
                Self {
                    observation: None,
                    action: unit_actions,
                    reward: (f64::MIN, f64::MAX),
                    max_episode_steps: MAX_EPISODE_STEPS,
                }
            }
        }
    }

    /// Checks that every value of `obs` is finite and inside its field's bounds.
    pub fn check_observation(&self, obs: &Observation, what: &str) -> Result<(), Error> {
        for (name, array) in &obs.0 {
            let space = match &self.observation {
                Some(Space::Dict(dict)) => dict.spaces.get(name).and_then(Space::as_box),
                Some(Space::Box(space)) => Some(space),
                None => None,
            };
            let bounds = |i: usize| space.map_or((f64::MIN, f64::MAX), |s| s.bounds(i));
            if let Some(i) = first_outside(array, bounds) {
                let value = array.to_f32_vec()[i];
                let (low, high) = bounds(i);
                return Err(Error::bad_request(format!(
                    "{what}[{name:?}][{i}] is {value}: observations must be finite and within \
                     the task's bounds [{low}, {high}]"
                )));
            }
        }
        Ok(())
    }

    /// Checks that `action` has the task's length and its values are finite and in bounds.
    pub fn check_action(&self, action: &[f32]) -> Result<(), Error> {
        let outside = action
            .iter()
            .zip(&self.action)
            .position(|(&a, &(low, high))| !a.is_finite() || !within(a as f64, low, high));
        if action.len() != self.action.len() || outside.is_some() {
            return Err(Error::invalid_action(format!(
                "the action must be {} finite numbers within the task's bounds {:?}, got {action:?}",
                self.action.len(),
                self.action
            )));
        }
        Ok(())
    }

    /// Checks that `reward` is finite and within the task's range.
    pub fn check_reward(&self, reward: f64) -> Result<(), Error> {
        let (low, high) = self.reward;
        if !reward.is_finite() || !within(reward, low, high) {
            return Err(Error::bad_request(format!(
                "reward {reward} is not within the task's range [{low}, {high}]"
            )));
        }
        Ok(())
    }
}

/// Whether `x` lies in `[low, high]`, allowing float32 rounding.
fn within(x: f64, low: f64, high: f64) -> bool {
    let slack = |bound: f64| 1e-6 * bound.abs().max(1.0);
    x >= low - slack(low) && x <= high + slack(high)
}

/// The first element of `array` that is not finite or lies outside `bounds(i)`.
fn first_outside(array: &Array, bounds: impl Fn(usize) -> (f64, f64)) -> Option<usize> {
    let check = |i: usize, x: f64| {
        let (low, high) = bounds(i);
        !x.is_finite() || !within(x, low, high)
    };
    match array.as_f32() {
        Some(values) => values.iter().enumerate().position(|(i, &x)| check(i, x as f64)),
        // uint8 images: always finite; their bounds are checked all the same.
        None => array.to_f32_vec().iter().enumerate().position(|(i, &x)| check(i, x as f64)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fowm_lab::method::Method;
    use fowm_proto::ObsMode;

    fn reach_bounds() -> TaskBounds {
        let info = RunInfo {
            task: "xarm/reach".into(),
            method: Method::Fowm,
            dataset: None,
            seed: 0,
            obs_mode: ObsMode::State,
            observations: Default::default(),
            action_dim: 3,
            init_from: None,
        };
        TaskBounds::for_run(&info, &Config::default())
    }

    #[test]
    fn non_finite_and_out_of_range_values_are_named() {
        let bounds = reach_bounds();
        let state = |x: f32| Observation::single("state", Array::from_f32(vec![x; 14]));
        bounds.check_observation(&state(0.1), "obs").unwrap();
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let err = bounds.check_observation(&state(bad), "next_obs").unwrap_err();
            assert!(err.message.contains("next_obs[\"state\"][0]"), "{err}");
        }
        bounds.check_action(&[1.0, -1.0, 0.0]).unwrap();
        assert!(bounds.check_action(&[1.5, 0.0, 0.0]).is_err());
        assert!(bounds.check_action(&[f32::NAN, 0.0, 0.0]).is_err());
        assert!(bounds.check_action(&[0.0, 0.0]).is_err());
        bounds.check_reward(-0.3).unwrap();
        for bad in [1e38, f64::NAN, 0.5, -1e6] {
            let err = bounds.check_reward(bad).unwrap_err();
            assert!(err.message.contains("not within the task's range"), "{bad}: {err}");
        }
        // Config::default() repeats each action twice: 25 agent steps of 50 env steps.
        assert_eq!(bounds.max_episode_steps, 25);
    }
}
