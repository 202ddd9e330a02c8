//! Trained agents as collection policies (`collect --policy checkpoint:PATH`): each worker loads
//! its own copy and acts as in training, with exploration noise.

use crate::actor::Actor;
use crate::checkpoint::load_agent;
use crate::learner::Learner;
use fowm_data::collect::{AgentPolicies, CollectPlan, Policy};
use fowm_envs::{Env, Observation};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use tch::Device;

/// Loads checkpoints on the CPU.
pub struct Checkpoints;

impl AgentPolicies for Checkpoints {
    fn check(&self, checkpoint: &Path, plan: &CollectPlan) -> anyhow::Result<()> {
        let (info, config, _) = load_agent(checkpoint, Device::Cpu)?;
        let asked = plan.options.obs;
        anyhow::ensure!(
            info.obs_mode == asked && config.action_repeat == plan.options.action_repeat,
            "the agent in {} observes {} at action repeat {}; this collection asks for {asked} at \
             {} (pass --obs and --action-repeat to match)",
            checkpoint.display(),
            info.obs_mode,
            config.action_repeat,
            plan.options.action_repeat
        );
        Ok(())
    }

    fn load(&self, checkpoint: &Path) -> anyhow::Result<Box<dyn Policy>> {
        let (_, config, learner) = load_agent(checkpoint, Device::Cpu)?;
        let actor = Actor::new(learner.method, &config);
        Ok(Box::new(AgentPolicy { learner, actor, rng: ChaCha8Rng::seed_from_u64(0) }))
    }
}

/// One worker's agent.
struct AgentPolicy {
    learner: Learner,
    actor: Actor,
    rng: ChaCha8Rng,
}

impl Policy for AgentPolicy {
    fn start_episode(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        tch::manual_seed(seed as i64);
        self.actor.reset();
    }

    fn act(&mut self, _env: &mut dyn Env, obs: &Observation) -> anyhow::Result<Vec<f32>> {
        self.actor.act(&self.learner, obs, true, &mut self.rng)
    }
}
