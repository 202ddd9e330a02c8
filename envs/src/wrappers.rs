//! Env wrappers for any [`Env`]: the [`Wrapper`] trait, action repeat and frame stacking.

use crate::env::Env;
use fowm_proto::{
    Array, ArrayData, BoxSpace, DictSpace, EnvSpec, Error, Observation, ResetOutcome, Space,
    StepOutcome,
};
use std::collections::VecDeque;

/// An env around an inner env, changing some of what it does. Every `Wrapper` is an [`Env`]
/// (through the blanket impl below): a wrapper overrides the methods it changes, and the rest
/// are forwarded to the inner env by this trait's default methods, in this one place.
///
/// The methods mirror [`Env`]'s, with a `wrapper_` prefix so that calls stay unambiguous where
/// both traits are in scope. A method added to [`Env`] needs its forward here and in the blanket
/// impl, or wrappers would silently answer `Env`'s default instead of the inner env's.
pub trait Wrapper: Send {
    /// The wrapped env.
    type Inner: Env + ?Sized;

    fn inner(&self) -> &Self::Inner;

    fn inner_mut(&mut self) -> &mut Self::Inner;

    /// [`Env::spec`].
    fn wrapper_spec(&self) -> &EnvSpec {
        self.inner().spec()
    }

    /// [`Env::reset`].
    fn wrapper_reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        self.inner_mut().reset(seed)
    }

    /// [`Env::step`].
    fn wrapper_step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        self.inner_mut().step(action)
    }

    /// [`Env::reward_range`].
    fn wrapper_reward_range(&self) -> (f64, f64) {
        self.inner().reward_range()
    }

    /// [`Env::expert_action`].
    fn wrapper_expert_action(&mut self) -> Result<Vec<f32>, Error> {
        self.inner_mut().expert_action()
    }

    /// [`Env::render`].
    fn wrapper_render(&mut self, size: u32) -> Result<Array, Error> {
        self.inner_mut().render(size)
    }

    /// [`Env::emergency_stop`].
    fn wrapper_emergency_stop(&mut self) -> Result<(), Error> {
        self.inner_mut().emergency_stop()
    }

    /// [`Env::close`].
    fn wrapper_close(&mut self) -> Result<(), Error> {
        self.inner_mut().close()
    }
}

impl<W: Wrapper> Env for W {
    fn spec(&self) -> &EnvSpec {
        self.wrapper_spec()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        self.wrapper_reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        self.wrapper_step(action)
    }
    fn reward_range(&self) -> (f64, f64) {
        self.wrapper_reward_range()
    }
    fn expert_action(&mut self) -> Result<Vec<f32>, Error> {
        self.wrapper_expert_action()
    }
    fn render(&mut self, size: u32) -> Result<Array, Error> {
        self.wrapper_render(size)
    }
    fn emergency_stop(&mut self) -> Result<(), Error> {
        self.wrapper_emergency_stop()
    }
    fn close(&mut self) -> Result<(), Error> {
        self.wrapper_close()
    }
}

/// A boxed env is the wrapper that changes nothing (`Box<dyn Env>` is an [`Env`] through this).
impl<E: Env + ?Sized> Wrapper for Box<E> {
    type Inner = E;

    fn inner(&self) -> &E {
        self
    }

    fn inner_mut(&mut self) -> &mut E {
        self
    }
}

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

impl<E: Env> Wrapper for ActionRepeat<E> {
    type Inner = E;

    fn inner(&self) -> &E {
        &self.env
    }

    fn inner_mut(&mut self) -> &mut E {
        &mut self.env
    }

    fn wrapper_spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Up to `repeat` inner steps' rewards, summed (fewer when the episode ends first, so the sum
    /// may also be one step's when that is outside `repeat` times the range).
    fn wrapper_reward_range(&self) -> (f64, f64) {
        let (low, high) = self.env.reward_range();
        let k = self.repeat as f64;
        (low.min(k * low), high.max(k * high))
    }

    fn wrapper_step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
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

impl<E: Env> Wrapper for FrameStack<E> {
    type Inner = E;

    fn inner(&self) -> &E {
        &self.env
    }

    fn inner_mut(&mut self) -> &mut E {
        &mut self.env
    }

    fn wrapper_spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn wrapper_reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        let outcome = self.env.reset(seed)?;
        self.history.clear();
        for _ in 0..self.frames {
            self.history.push_back(outcome.obs.clone());
        }
        Ok(ResetOutcome { obs: self.stacked(), info: outcome.info })
    }

    fn wrapper_step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        let outcome = self.env.step(action)?;
        if self.history.len() == self.frames {
            self.history.pop_front();
        }
        self.history.push_back(outcome.obs.clone());
        Ok(StepOutcome { obs: self.stacked(), ..outcome })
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

#[cfg(test)]
mod forwarding_tests {
    use super::*;
    use fowm_proto::{DType, Info};
    use std::sync::{Arc, Mutex};

    type Log = Arc<Mutex<Vec<String>>>;

    /// An env that logs the calls that reach it.
    struct Recorder {
        spec: EnvSpec,
        log: Log,
    }

    fn recorder() -> (Recorder, Log) {
        let space = Space::Box(BoxSpace::uniform(DType::Float32, vec![2], -1.0, 1.0));
        let spec = EnvSpec {
            task: "test/recorder".to_owned(),
            observation_space: space.clone(),
            action_space: space,
            max_episode_steps: 10,
            step_seconds: 0.5,
        };
        let log = Log::default();
        (Recorder { spec, log: log.clone() }, log)
    }

    impl Recorder {
        fn record(&self, call: String) {
            self.log.lock().unwrap().push(call);
        }
    }

    fn obs() -> Observation {
        Observation::single("state", Array::from_f32(vec![1.0, 2.0]))
    }

    impl Env for Recorder {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
            self.record(format!("reset {seed:?}"));
            Ok(ResetOutcome { obs: obs(), info: Info::new() })
        }
        fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
            self.record(format!("step {action:?}"));
            Ok(StepOutcome {
                obs: obs(),
                reward: 1.0,
                terminated: false,
                truncated: false,
                info: Info::new(),
                reset: None,
            })
        }
        fn expert_action(&mut self) -> Result<Vec<f32>, Error> {
            self.record("expert_action".to_owned());
            Ok(vec![0.25, -0.5])
        }
        fn render(&mut self, size: u32) -> Result<Array, Error> {
            self.record(format!("render {size}"));
            Ok(Array::from_u8(vec![3, 1, 1], vec![1, 2, 3]).unwrap())
        }
        fn emergency_stop(&mut self) -> Result<(), Error> {
            self.record("emergency_stop".to_owned());
            Ok(())
        }
        fn close(&mut self) -> Result<(), Error> {
            self.record("close".to_owned());
            Ok(())
        }
    }

    /// Calls the methods no wrapper changes and returns the calls that reached the recorder.
    fn unchanged_calls(mut env: impl Env, log: &Log) -> Vec<String> {
        log.lock().unwrap().clear();
        assert_eq!(env.expert_action().unwrap(), vec![0.25, -0.5]);
        assert_eq!(env.render(7).unwrap().as_u8(), Some(&[1, 2, 3][..]));
        env.emergency_stop().unwrap();
        env.close().unwrap();
        std::mem::take(&mut *log.lock().unwrap())
    }

    #[test]
    fn wrappers_forward_what_they_do_not_change() {
        let expected = ["expert_action", "render 7", "emergency_stop", "close"];
        let (env, log) = recorder();
        assert_eq!(unchanged_calls(ActionRepeat::new(env, 2), &log), expected);
        let (env, log) = recorder();
        assert_eq!(unchanged_calls(FrameStack::new(env, 3), &log), expected);
        let (env, log) = recorder();
        assert_eq!(unchanged_calls(Box::new(env) as Box<dyn Env>, &log), expected);
        let (env, log) = recorder();
        let nested = FrameStack::new(ActionRepeat::new(Box::new(env) as Box<dyn Env>, 2), 2);
        assert_eq!(unchanged_calls(Box::new(nested) as Box<dyn Env>, &log), expected);
    }

    #[test]
    fn wrappers_change_what_they_override() {
        let (env, log) = recorder();
        let mut env = FrameStack::new(ActionRepeat::new(env, 2), 2);
        assert_eq!(env.spec().max_episode_steps, 5);
        assert_eq!(env.spec().observation_space.as_box().unwrap().shape, vec![4]);
        let reset = env.reset(Some(5)).unwrap();
        assert_eq!(reset.obs.get("state").unwrap().as_f32(), Some(&[1.0, 2.0, 1.0, 2.0][..]));
        assert_eq!(env.step(&[0.5, 0.0]).unwrap().reward, 2.0);
        assert_eq!(*log.lock().unwrap(), ["reset Some(5)", "step [0.5, 0.0]", "step [0.5, 0.0]"]);
        assert_eq!(Wrapper::inner(&env).spec().max_episode_steps, 5);
        assert_eq!(Wrapper::inner(Wrapper::inner(&env)).spec().max_episode_steps, 10);
    }
}
