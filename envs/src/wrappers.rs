//! Env wrappers for any [`Env`]: action repeat and frame stacking.

use crate::env::Env;
use fowm_proto::{
    Array, ArrayData, BoxSpace, DictSpace, EnvSpec, Error, Observation, ResetOutcome, Space,
    StepOutcome,
};
use std::collections::VecDeque;

/// Applies each action `repeat` times, summing the rewards; stops early when the episode ends.
pub struct ActionRepeat<E> {
    env: E,
    repeat: u32,
    spec: EnvSpec,
}

impl<E: Env> ActionRepeat<E> {
    pub fn new(env: E, repeat: u32) -> Self {
        let repeat = repeat.max(1);
        let mut spec = env.spec().clone();
        spec.max_episode_steps = spec.max_episode_steps.div_ceil(repeat);
        spec.step_seconds *= repeat as f64;
        Self { env, repeat, spec }
    }
}

impl<E: Env> Env for ActionRepeat<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        self.env.reset(seed)
    }

    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        let mut outcome = self.env.step(action)?;
        for _ in 1..self.repeat {
            if outcome.terminated || outcome.truncated {
                break;
            }
            let next = self.env.step(action)?;
            outcome = StepOutcome { reward: outcome.reward + next.reward, ..next };
        }
        Ok(outcome)
    }

    fn expert_action(&mut self) -> Result<Vec<f32>, Error> {
        self.env.expert_action()
    }

    fn render(&mut self, size: u32) -> Result<Array, Error> {
        self.env.render(size)
    }

    fn close(&mut self) -> Result<(), Error> {
        self.env.close()
    }
}

/// Observations are the last `frames` observations, concatenated along their first axis (a 3×H×W
/// image becomes 3k×H×W, a state vector of n becomes k·n); a reset repeats the first observation.
pub struct FrameStack<E> {
    env: E,
    frames: usize,
    history: VecDeque<Observation>,
    spec: EnvSpec,
}

impl<E: Env> FrameStack<E> {
    pub fn new(env: E, frames: u32) -> Self {
        let frames = frames.max(1) as usize;
        let mut spec = env.spec().clone();
        spec.observation_space = stacked_space(&spec.observation_space, frames);
        Self { env, frames, history: VecDeque::with_capacity(frames), spec }
    }

    fn stacked(&self) -> Observation {
        let newest = self.history.back().expect("a reset fills the history");
        let mut out = Observation::default();
        for key in newest.keys() {
            let parts: Vec<&Array> = self
                .history
                .iter()
                .map(|o| o.get(key).expect("every frame has every key"))
                .collect();
            out.insert(key, concat_first_axis(&parts));
        }
        out
    }
}

impl<E: Env> Env for FrameStack<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        let outcome = self.env.reset(seed)?;
        self.history.clear();
        for _ in 0..self.frames {
            self.history.push_back(outcome.obs.clone());
        }
        Ok(ResetOutcome { obs: self.stacked(), info: outcome.info })
    }

    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        let outcome = self.env.step(action)?;
        if self.history.len() == self.frames {
            self.history.pop_front();
        }
        self.history.push_back(outcome.obs.clone());
        Ok(StepOutcome { obs: self.stacked(), ..outcome })
    }

    fn expert_action(&mut self) -> Result<Vec<f32>, Error> {
        self.env.expert_action()
    }

    fn render(&mut self, size: u32) -> Result<Array, Error> {
        self.env.render(size)
    }

    fn close(&mut self) -> Result<(), Error> {
        self.env.close()
    }
}

fn stacked_space(space: &Space, frames: usize) -> Space {
    match space {
        Space::Box(b) => {
            let mut shape = b.shape.clone();
            if let Some(first) = shape.first_mut() {
                *first *= frames;
            }
            let repeat = |v: &Vec<f64>| if v.len() == 1 { v.clone() } else { v.repeat(frames) };
            Space::Box(BoxSpace {
                dtype: b.dtype,
                shape,
                low: repeat(&b.low),
                high: repeat(&b.high),
            })
        }
        Space::Dict(d) => Space::Dict(DictSpace {
            spaces: d.spaces.iter().map(|(k, s)| (k.clone(), stacked_space(s, frames))).collect(),
        }),
    }
}

/// Concatenates same-dtype, same-shape arrays along the first axis.
fn concat_first_axis(parts: &[&Array]) -> Array {
    let mut shape = parts[0].shape().to_vec();
    shape[0] *= parts.len();
    let data = match parts[0].data() {
        ArrayData::Uint8(_) => ArrayData::Uint8(
            parts.iter().flat_map(|a| a.as_u8().unwrap().iter().copied()).collect(),
        ),
        ArrayData::Float32(_) => ArrayData::Float32(
            parts.iter().flat_map(|a| a.as_f32().unwrap().iter().copied()).collect(),
        ),
        ArrayData::Float64(_) => ArrayData::Float64(
            parts
                .iter()
                .flat_map(|a| if let ArrayData::Float64(v) = a.data() { v.clone() } else { vec![] })
                .collect(),
        ),
    };
    Array::new(shape, data).expect("stacked frames fill the stacked shape")
}

#[cfg(all(test, feature = "sim"))]
mod tests {
    use super::*;
    use crate::make_xarm;

    #[test]
    fn action_repeat_sums_rewards_and_shortens_episodes() {
        let mut plain = make_xarm("xarm/reach").unwrap();
        let mut repeated = ActionRepeat::new(make_xarm("xarm/reach").unwrap(), 2);
        assert_eq!(repeated.spec().max_episode_steps, 25);
        plain.reset(Some(3)).unwrap();
        repeated.reset(Some(3)).unwrap();
        let a = [0.2, -0.1, 0.3];
        let r1 = plain.step(&a).unwrap().reward;
        let two = plain.step(&a).unwrap();
        let both = repeated.step(&a).unwrap();
        assert!((both.reward - (r1 + two.reward)).abs() < 1e-12);
        assert_eq!(both.obs, two.obs);
        let mut steps = 1;
        while !repeated.step(&a).unwrap().truncated {
            steps += 1;
        }
        assert_eq!(steps + 1, 25);
    }

    #[test]
    fn frame_stack_concatenates_the_last_frames() {
        let mut env = FrameStack::new(make_xarm("xarm/reach").unwrap(), 3);
        assert_eq!(env.spec().observation_space.as_box().unwrap().shape, vec![42]);
        let first = env.reset(Some(0)).unwrap().obs;
        let s = first.get("state").unwrap().as_f32().unwrap().to_vec();
        assert_eq!(&s[..14], &s[14..28]);
        let next = env.step(&[1.0, 0.0, 0.0]).unwrap().obs;
        let n = next.get("state").unwrap().as_f32().unwrap().to_vec();
        assert_eq!(&n[..28], &s[14..42], "older frames shift towards the front");
        assert_ne!(&n[28..], &s[28..]);
    }
}
