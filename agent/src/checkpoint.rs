//! RUN/checkpoint.safetensors: model, target, both optimisers and the loop's counters, written
//! atomically (temporary file, fsync, rename, folder fsync); and loading a trained agent from it.

use crate::learner::Learner;
use crate::model::StateNorm;
use anyhow::Context;
use fowm_lab::config::Config;
use fowm_lab::run::{read_run, RunInfo};
use std::collections::HashMap;
use std::path::Path;
use tch::{Device, Tensor};

/// Progress counters of the training loop, saved with the weights.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Counters {
    pub offline_updates: usize,
    pub online_steps: usize,
    pub episodes: usize,
}

/// Keys (after `model.` / `target.`) of the state standardisation, when the model has one.
const STATE_MEAN: &str = "state_norm.mean";
const STATE_STD: &str = "state_norm.std";

/// The checkpoint's file name in a run folder.
pub const CHECKPOINT: &str = "checkpoint.safetensors";

/// Writes `dir`'s checkpoint.
pub fn save(dir: &Path, learner: &Learner, counters: Counters) -> anyhow::Result<()> {
    let mut named: Vec<(String, Tensor)> = Vec::new();
    for (prefix, model) in [("model", &learner.model), ("target", &learner.target)] {
        named.extend(model.vs.variables().into_iter().map(|(n, t)| (format!("{prefix}.{n}"), t)));
        if let Some(norm) = model.state_norm() {
            named.push((format!("{prefix}.{STATE_MEAN}"), norm.mean.shallow_clone()));
            named.push((format!("{prefix}.{STATE_STD}"), norm.std.shallow_clone()));
        }
    }
    named.extend(learner.model_optim.state("optim.model"));
    named.extend(learner.pi_optim.state("optim.pi"));
    let values =
        [counters.offline_updates, counters.online_steps, counters.episodes, learner.updates]
            .map(|v| v as i64);
    named.push(("counters".into(), Tensor::from_slice(&values)));
    let poisoned: Vec<&str> =
        named.iter().filter(|(_, t)| !is_finite(t)).map(|(n, _)| n.as_str()).collect();
    anyhow::ensure!(
        poisoned.is_empty(),
        "not saved: {} of {} tensors hold NaN or infinite values ({}{}); the checkpoint on disk \
         is kept",
        poisoned.len(),
        named.len(),
        poisoned[..poisoned.len().min(3)].join(", "),
        if poisoned.len() > 3 { ", ..." } else { "" }
    );
    let refs: Vec<(&str, &Tensor)> = named.iter().map(|(n, t)| (n.as_str(), t)).collect();
    fowm_common::write_atomically_with(&dir.join(CHECKPOINT), |temporary| {
        Tensor::write_safetensors(&refs, temporary).context("cannot write the checkpoint")
    })
}

/// Whether every value of `t` is finite (integer tensors always are).
pub fn is_finite(t: &Tensor) -> bool {
    !t.is_floating_point() || t.isfinite().all().int64_value(&[]) != 0
}

/// Loads a checkpoint into `learner`; returns its counters.
pub fn load(path: &Path, learner: &mut Learner) -> anyhow::Result<Counters> {
    let saved: HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .with_context(|| format!("cannot read checkpoint {}", path.display()))?
        .into_iter()
        .collect();
    for (prefix, model) in [("model", &mut learner.model), ("target", &mut learner.target)] {
        tch::no_grad(|| -> anyhow::Result<()> {
            for (name, mut t) in model.vs.variables() {
                let key = format!("{prefix}.{name}");
                let value = saved.get(&key).with_context(|| {
                    format!("{}: lacks {key} (another model shape?)", path.display())
                })?;
                anyhow::ensure!(
                    value.size() == t.size(),
                    "{}: {key} has shape {:?}, the model {:?}",
                    path.display(),
                    value.size(),
                    t.size()
                );
                t.copy_(value);
            }
            Ok(())
        })?;
        // Checkpoints written before the standardisation existed have none: raw states.
        let norm = match (
            saved.get(&format!("{prefix}.{STATE_MEAN}")),
            saved.get(&format!("{prefix}.{STATE_STD}")),
        ) {
            (Some(mean), Some(std)) => Some(StateNorm { mean: mean.copy(), std: std.copy() }),
            (None, None) => None,
            _ => anyhow::bail!(
                "{}: has only half of {prefix}'s state standardisation",
                path.display()
            ),
        };
        model.set_state_norm(norm).with_context(|| format!("{}", path.display()))?;
    }
    learner.model_optim.load_state("optim.model", &saved)?;
    learner.pi_optim.load_state("optim.pi", &saved)?;
    let counters = saved.get("counters").context("the checkpoint lacks counters")?;
    let c: Vec<i64> = Vec::<i64>::try_from(counters).context("counters")?;
    anyhow::ensure!(c.len() == 4, "the checkpoint's counters are malformed");
    learner.updates = c[3] as usize;
    Ok(Counters {
        offline_updates: c[0] as usize,
        online_steps: c[1] as usize,
        episodes: c[2] as usize,
    })
}

/// Loads a trained agent from a checkpoint in a run folder (with its config.toml and run.toml).
pub fn load_agent(checkpoint: &Path, device: Device) -> anyhow::Result<(RunInfo, Config, Learner)> {
    let dir = checkpoint.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let (info, config) = read_run(dir)?;
    let mut learner = crate::Learner::for_run(&info, &config, device)?;
    load(checkpoint, &mut learner)?;
    Ok((info, config, learner))
}
