//! RUN/checkpoint.safetensors: model, target, both optimisers and the loop's counters, written
//! atomically (temporary file, fsync, rename, folder fsync); loading a trained agent from it, and
//! starting a new run from another run's weights (`train --init-from`).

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
    save_as(&dir.join(CHECKPOINT), learner, counters)
}

/// The file name of a checkpoint the agent service saves after `updates` updates (beside the
/// run's own, which it keeps).
pub fn served_name(updates: usize) -> String {
    format!("served-{updates:07}.safetensors")
}

/// Writes a checkpoint to `path`, atomically; refuses one that holds a non-finite value.
pub fn save_as(path: &Path, learner: &Learner, counters: Counters) -> anyhow::Result<()> {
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
    fowm_common::write_atomically_with(path, |temporary| {
        Tensor::write_safetensors(&refs, temporary).context("cannot write the checkpoint")
    })
}

/// Whether every value of `t` is finite (integer tensors always are).
pub fn is_finite(t: &Tensor) -> bool {
    !t.is_floating_point() || t.isfinite().all().int64_value(&[]) != 0
}

/// The checkpoint `path` names: the file itself, or RUN/checkpoint.safetensors of a run folder;
/// an error that names what is missing otherwise.
pub fn resolve(path: &Path) -> anyhow::Result<std::path::PathBuf> {
    if path.is_dir() {
        let file = path.join(CHECKPOINT);
        anyhow::ensure!(
            file.is_file(),
            "{} is a folder without a {CHECKPOINT} (not a run folder, or a run that has not \
             saved one yet)",
            path.display()
        );
        return Ok(file);
    }
    anyhow::ensure!(path.is_file(), "no checkpoint or run folder at {}", path.display());
    Ok(path.to_owned())
}

/// The tensors of the checkpoint at `path` by name.
fn read(path: &Path) -> anyhow::Result<HashMap<String, Tensor>> {
    Ok(Tensor::read_safetensors(path)
        .with_context(|| format!("cannot read checkpoint {}", path.display()))?
        .into_iter()
        .collect())
}

/// Why a model tensor could not be taken from a checkpoint, if it could not.
fn mismatch(saved: &HashMap<String, Tensor>, key: &str, here: &[i64]) -> Option<String> {
    match saved.get(key) {
        None => Some(format!("{key} (not in the checkpoint)")),
        Some(value) if value.size() != here => {
            Some(format!("{key} ({:?} there, {here:?} here)", value.size()))
        }
        Some(_) => None,
    }
}

/// Copies the model's and the target's weights and state standardisations from `saved` into
/// `learner`: every tensor, or with `partial` those of the same name and shape. Returns what it
/// took ([`Initialised`]); without `partial`, any tensor that does not fit is an error that
/// names them and nothing is copied.
fn load_models(
    saved: &HashMap<String, Tensor>,
    path: &Path,
    learner: &mut Learner,
    partial: bool,
) -> anyhow::Result<Initialised> {
    let mut left = Vec::new();
    let mut standardisation = true;
    for (prefix, model) in [("model", &learner.model), ("target", &learner.target)] {
        for (name, t) in model.vs.variables() {
            left.extend(mismatch(saved, &format!("{prefix}.{name}"), &t.size()));
        }
    }
    anyhow::ensure!(
        partial || left.is_empty(),
        "{}: {} of the model's tensors do not fit it (another task's observations or actions, or \
         other sizes?): {}{}",
        path.display(),
        left.len(),
        left[..left.len().min(4)].join(", "),
        if left.len() > 4 { ", ..." } else { "" }
    );
    for (prefix, model) in [("model", &mut learner.model), ("target", &mut learner.target)] {
        tch::no_grad(|| {
            for (name, mut t) in model.vs.variables() {
                let key = format!("{prefix}.{name}");
                if mismatch(saved, &key, &t.size()).is_none() {
                    t.copy_(&saved[&key]);
                }
            }
        });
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
        let fits = norm.as_ref().is_none_or(|n| Some(n.mean.size()[0]) == model.state_dim());
        match (fits, partial) {
            (true, _) => {
                model.set_state_norm(norm).with_context(|| format!("{}", path.display()))?
            }
            (false, true) => {
                left.push(format!("{prefix}.state_norm (another state size)"));
                standardisation = false;
            }
            (false, false) => anyhow::bail!(
                "{}: {prefix}'s state standardisation is for another state size",
                path.display()
            ),
        }
    }
    Ok(Initialised { standardisation, fresh: left })
}

/// What a run took from another run's checkpoint ([`init_from`]).
#[derive(Debug)]
pub struct Initialised {
    /// Whether the state standardisation (or its absence: raw states) came with the weights.
    pub standardisation: bool,
    /// The tensors left as initialised (with `partial`), with why.
    pub fresh: Vec<String>,
}

/// Starts `learner` from the weights (model, target, state standardisation) of the checkpoint at
/// `path`, with its optimisers' state too if `optimiser`; its counters are not taken (the run
/// starts at step 0). Tensors of another name or shape are an error naming them, unless
/// `partial`: then they keep their initialisation and are returned (not with `optimiser`).
pub fn init_from(
    path: &Path,
    learner: &mut Learner,
    optimiser: bool,
    partial: bool,
) -> anyhow::Result<Initialised> {
    let saved = read(path)?;
    let taken = load_models(&saved, path, learner, partial)?;
    if optimiser {
        anyhow::ensure!(
            taken.fresh.is_empty(),
            "{}: cannot take the optimisers' state when not every tensor fits ({})",
            path.display(),
            taken.fresh.join(", ")
        );
        load_optimisers(&saved, learner)?;
    }
    Ok(taken)
}

fn load_optimisers(saved: &HashMap<String, Tensor>, learner: &mut Learner) -> anyhow::Result<()> {
    learner.model_optim.load_state("optim.model", saved)?;
    learner.pi_optim.load_state("optim.pi", saved)
}

/// Loads a checkpoint into `learner`; returns its counters.
pub fn load(path: &Path, learner: &mut Learner) -> anyhow::Result<Counters> {
    let saved = read(path)?;
    load_models(&saved, path, learner, false)?;
    load_optimisers(&saved, learner)?;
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

/// Loads a trained agent from a checkpoint in a run folder (with its config.toml and run.toml),
/// or from a run folder's checkpoint.
pub fn load_agent(checkpoint: &Path, device: Device) -> anyhow::Result<(RunInfo, Config, Learner)> {
    let checkpoint = &resolve(checkpoint)?;
    let dir = checkpoint.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let (info, config) = read_run(dir)?;
    let mut learner = crate::Learner::for_run(&info, &config, device)?;
    load(checkpoint, &mut learner)?;
    Ok((info, config, learner))
}
