//! Non-finite data never reaches a model that acts or is saved: an update with a non-finite loss or
//! gradient is not applied (and is counted), and a model holding a non-finite weight is not saved.

use fowm_agent::checkpoint::{self, Counters};
use fowm_agent::model::{ObsSpec, Told};
use fowm_agent::replay::{Buffers, Layout, ReplayBuffer, StoredEpisode};
use fowm_agent::{Config, Learner, Method};
use rand::SeedableRng;
use tch::{Device, Tensor};

fn small_learner() -> Learner {
    let config =
        Config { mlp_dim: 32, latent_dim: 16, horizon: 2, batch_size: 8, ..Config::default() };
    let spec = ObsSpec { state_dim: Some(4), rgb_shape: None };
    let model = Told::new(&spec, 2, &config, Device::Cpu).unwrap();
    let target = Told::new(&spec, 2, &config, Device::Cpu).unwrap();
    Learner::new(Method::Fowm, config, model, target, 0)
}

/// Buffers holding one 10-step episode whose rewards are all `reward`.
fn buffers(reward: f32) -> Buffers {
    let layout = Layout { state_dim: 4, rgb_shape: None, action_dim: 2 };
    let mut offline = ReplayBuffer::new(layout, 2, 0.6, None);
    let steps = 10;
    let episode = StoredEpisode::new(
        (0..(steps + 1) * 4).map(|i| (i as f32 * 0.01).sin()).collect(),
        Vec::new(),
        vec![0.1; steps * 2],
        vec![reward; steps],
        vec![0.0; steps],
    );
    offline.push(episode).unwrap();
    Buffers::new(Some(offline), layout, 2, 0.6, 10_000, true)
}

fn weights(model: &Told) -> Vec<(String, Tensor)> {
    let mut all: Vec<_> =
        model.vs.variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect();
    all.sort_by(|a, b| a.0.cmp(&b.0));
    all
}

fn update(learner: &mut Learner, buffers: &Buffers) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let batch = buffers.sample(8, 1.0, false, 0.4, Device::Cpu, &mut rng).unwrap();
    learner.update(&batch);
}

#[test]
fn an_update_on_non_finite_rewards_is_skipped_and_counted() {
    let mut learner = small_learner();
    let before = weights(&learner.model);
    update(&mut learner, &buffers(f32::NAN));
    assert_eq!(learner.skipped_updates, 1);
    for ((name, was), (_, now)) in before.iter().zip(weights(&learner.model)) {
        assert!(was.equal(&now), "{name} changed in a skipped update");
    }
    assert!(learner.model.non_finite_weights().is_empty());
    // Finite data updates as before.
    update(&mut learner, &buffers(0.5));
    assert_eq!(learner.skipped_updates, 1);
    assert!(before
        .iter()
        .zip(weights(&learner.model))
        .any(|((_, was), (_, now))| !was.equal(&now)));
}

#[test]
fn a_model_with_a_non_finite_weight_is_not_saved() {
    let dir = tempfile::tempdir().unwrap();
    let learner = small_learner();
    checkpoint::save(dir.path(), &learner, Counters::default()).unwrap();
    let path = dir.path().join(checkpoint::CHECKPOINT);
    let saved = std::fs::read(&path).unwrap();
    let (name, weight) = learner.model.vs.variables().into_iter().next().unwrap();
    tch::no_grad(|| {
        let _ = weight.view([-1]).get(0).fill_(f64::NAN);
    });
    assert_eq!(learner.model.non_finite_weights(), [name]);
    let err = checkpoint::save(dir.path(), &learner, Counters::default()).unwrap_err();
    assert!(format!("{err:#}").contains("hold NaN or infinite values"), "{err:#}");
    assert_eq!(std::fs::read(&path).unwrap(), saved, "the last good checkpoint is kept");
}
