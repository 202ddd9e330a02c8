//! The agent's pieces on tiny tensors: loss formulas against hand-computed values, the planner on
//! toy models with a known best action (and an ensemble that disagrees), prioritised replay,
//! balanced sampling, image shifts, and TOLD's shapes.

use fowm_agent::learner::losses;
use fowm_agent::model::{ensemble_std, LatentModel, ObsBatch, ObsSpec, StateNorm, Told};
use fowm_agent::planner::Planner;
use fowm_agent::replay::{
    random_shift, sample_balanced, Buffers, Layout, ReplayBuffer, StoredEpisode,
};
use fowm_lab::config::Config;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

fn t(values: &[f32]) -> Tensor {
    Tensor::from_slice(values)
}

fn values(x: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(x.flatten(0, -1).to_kind(Kind::Float)).unwrap()
}

fn close(a: &[f32], b: &[f32]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() < 1e-5, "{a:?} != {b:?}");
    }
}

#[test]
fn expectile_awr_td_and_temporal_weights_match_hand_computation() {
    // diff = target − prediction: positive differences weigh τ, negative ones 1 − τ.
    close(
        &values(&losses::expectile(&t(&[2.0, -2.0, 0.5]), 0.9)),
        &[0.9 * 4.0, 0.1 * 4.0, 0.9 * 0.25],
    );
    // exp(β (Q − V)), clamped at 100: exp(3·0.5) = 4.4817, exp(3·2) = 403 → 100, exp(−3) = 0.0498.
    let w = losses::awr_weights(&t(&[1.0, 3.0, 0.0]), &t(&[0.5, 1.0, 1.0]), 3.0, 100.0);
    close(&values(&w), &[1.5f32.exp(), 100.0, (-3.0f32).exp()]);
    // r + γ (1 − done) V′.
    let td = losses::td_target(&t(&[1.0, 1.0]), &t(&[0.0, 1.0]), &t(&[2.0, 2.0]), 0.9);
    close(&values(&td), &[2.8, 1.0]);
    assert_eq!(losses::temporal_weights(0.5, 4), vec![1.0, 0.5, 0.25, 0.125]);
}

#[test]
fn q_uncertainty_is_the_ensemble_std_and_the_estimate_a_min_of_two() {
    let qs = t(&[1.0, 2.0, 3.0, 4.0, 5.0]).reshape([5, 1, 1]);
    close(&values(&ensemble_std(&qs)), &[2.5f32.sqrt()]);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..200 {
        let q = values(&fowm_agent::model::min_of_two(&qs, &mut rng))[0];
        assert!(q < 5.0, "the min of two distinct heads is never the largest");
        seen.insert(q as i32);
    }
    assert_eq!(seen.into_iter().collect::<Vec<_>>(), vec![1, 2, 3, 4]);
}

/// A 1-D toy world: the latent stays 0, reward = a (best action +1), and Q heads k·max(a, 0) with
/// k = −2..2 (mean 0, std 1.58·max(a, 0)): they disagree only for positive actions. π is 0.
struct Toy;

impl LatentModel for Toy {
    fn action_dim(&self) -> i64 {
        1
    }
    fn encode(&self, obs: &ObsBatch) -> Tensor {
        obs.state.as_ref().unwrap().zeros_like()
    }
    fn next(&self, z: &Tensor, a: &Tensor) -> (Tensor, Tensor) {
        (z.shallow_clone(), a.shallow_clone())
    }
    fn pi(&self, z: &Tensor) -> Tensor {
        z.zeros_like()
    }
    fn q_all(&self, _z: &Tensor, a: &Tensor) -> Tensor {
        let k = t(&[-2.0, -1.0, 0.0, 1.0, 2.0]).reshape([5, 1, 1]);
        k * a.clamp_min(0.0).unsqueeze(0)
    }
}

fn toy_plan(uncertainty_cost: f64) -> f32 {
    let config =
        Config { num_samples: 256, num_elites: 32, iterations: 6, horizon: 3, ..Config::default() };
    let mut planner = Planner::new(&config, uncertainty_cost);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    tch::manual_seed(1);
    let obs =
        ObsBatch { state: Some(Tensor::zeros([1, 1], (Kind::Float, Device::Cpu))), rgb: None };
    planner.plan(&Toy, &obs, false, &mut rng)[0]
}

/// The stats of a toy plan with `uncertainty_cost`, and the action it returned.
fn toy_plan_stats(uncertainty_cost: f64) -> (fowm_agent::planner::PlanStats, f32) {
    let config =
        Config { num_samples: 256, num_elites: 32, iterations: 6, horizon: 3, ..Config::default() };
    let mut planner = Planner::new(&config, uncertainty_cost);
    assert_eq!(planner.last_stats, None, "no stats before the first plan");
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    tch::manual_seed(1);
    let obs =
        ObsBatch { state: Some(Tensor::zeros([1, 1], (Kind::Float, Device::Cpu))), rgb: None };
    let action = planner.plan(&Toy, &obs, false, &mut rng)[0];
    (planner.last_stats.expect("stats of the plan"), action)
}

#[test]
fn the_planners_diagnostics_say_where_its_elites_came_from_and_what_it_expects() {
    // λ = 0: the elites take a ≈ 1 (reward a); π's samples (a ≈ 0) are never among them.
    let (greedy, action) = toy_plan_stats(0.0);
    assert_eq!(greedy.policy_elite_share, 0.0, "{greedy:?}");
    assert_eq!(greedy.penalty, 0.0, "no penalty with λ = 0");
    // The toy's R(z, a) is a: the predicted reward is the returned action's.
    assert!((greedy.predicted_reward - action as f64).abs() < 1e-6, "{greedy:?} {action}");
    // Three steps of reward ≈ 1 (γ = 0.9) and a terminal Q of π's action 0.
    assert!((2.5..=2.71).contains(&greedy.abs_value), "{greedy:?}");

    // λ = 1: the penalty 1.58·max(a, 0) outweighs the reward, the best actions are a ≈ 0 where
    // π's samples are: some elites are π's, and their penalty is small.
    let (careful, action) = toy_plan_stats(1.0);
    assert!(careful.policy_elite_share > 0.0, "{careful:?}");
    assert!(careful.penalty > 0.0 && careful.penalty < 0.2, "{careful:?}");
    assert!((careful.predicted_reward - action as f64).abs() < 1e-6, "{careful:?} {action}");
}

#[test]
fn the_planner_finds_the_best_action_and_avoids_disagreement_when_penalised() {
    let greedy = toy_plan(0.0);
    assert!(greedy > 0.9, "with λ = 0 the planner takes the rewarding action, got {greedy}");
    let careful = toy_plan(1.0);
    assert!(
        careful.abs() < 0.15,
        "with λ = 1 the penalty 1.58·a outweighs the reward a, got {careful}"
    );
}

fn episode(steps: usize, marker: f32) -> StoredEpisode {
    StoredEpisode::new(
        vec![marker; steps + 1],
        Vec::new(),
        vec![marker; steps],
        vec![marker; steps],
        vec![0.0; steps],
    )
}

fn layout() -> Layout {
    Layout { state_dim: 1, rgb_shape: None, action_dim: 1 }
}

#[test]
fn prioritised_replay_samples_by_priority_and_weights_by_importance() {
    let mut buffer = ReplayBuffer::new(layout(), 2, 1.0, None);
    buffer.push(episode(2, 0.0)).unwrap(); // every step starts a window: starts 0 and 1
    buffer.push(episode(1, 1.0)).unwrap(); // one window, running past the episode's end
    assert_eq!(buffer.windows(), 3);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let first = buffer.sample(1, 0.4, &mut rng).unwrap();
    // Priorities are stored as given + 10⁻⁶ (the original's eps): that window now has 2× the others'.
    buffer.update_priorities(&first.ids, &[2.0 - 1e-6]);
    let sample = buffer.sample(6000, 0.4, &mut rng).unwrap();
    let hot = first.ids[0];
    let share = sample.ids.iter().filter(|id| **id == hot).count() as f64 / 6000.0;
    assert!((share - 0.5).abs() < 0.03, "P ∝ p^α: expected 2/4, got {share}");
    // Weights (N P)^−β normalised by the max: a cold window (P = 1/4) has the max, the hot one
    // (3 · 0.5)^−0.4 / (3 · 0.25)^−0.4 = 2^−0.4.
    let weight_of = |hot_one: bool| {
        sample.weights[sample.ids.iter().position(|id| (*id == hot) == hot_one).unwrap()] as f64
    };
    assert!((weight_of(false) - 1.0).abs() < 1e-6);
    assert!((weight_of(true) - 2f64.powf(-0.4)).abs() < 1e-5, "{}", weight_of(true));
    // A new episode's windows start at the highest priority the buffer holds (2).
    buffer.push(episode(1, 3.0)).unwrap();
    let sample = buffer.sample(8000, 0.4, &mut rng).unwrap();
    let newest = sample.ids.iter().filter(|id| id.episode == 2).count() as f64 / 8000.0;
    assert!((newest - 2.0 / 6.0).abs() < 0.03, "the new window's share: {newest}");
    assert_eq!(sample.state.len(), 3);
    assert_eq!(sample.actions.len(), 2);
}

#[test]
fn windows_past_an_episodes_end_are_done_and_masked() {
    let mut buffer = ReplayBuffer::new(layout(), 3, 1.0, None);
    buffer.push(episode(2, 5.0)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let sample = buffer.sample(200, 0.4, &mut rng).unwrap();
    let from_start = |start| sample.ids.iter().position(|id| id.start == start).unwrap() as i64;
    let (from_start_0, from_start_1) = (from_start(0), from_start(1) as usize);
    // Start 1 of a 2-step episode: step 1 is its last, steps 2 and 3 lie past its end.
    let done: Vec<f32> = sample.done.iter().map(|d| d[from_start_1]).collect();
    assert_eq!(done, [1.0, 1.0, 1.0]);
    assert_eq!(sample.actions[1][from_start_1], 0.0, "no action past the newest episode's end");
    assert_eq!(sample.state[3][from_start_1], 5.0, "the last observation is repeated");
    let batch =
        fowm_agent::replay::Batch::from_samples(vec![(sample, false)], layout(), Device::Cpu);
    // The loss mask keeps every step up to the first done step, as the original's.
    let mask = |row| values(&batch.loss_mask().select(1, row).reshape([-1]));
    assert_eq!(mask(from_start_0), [1.0, 1.0, 0.0]);
    assert_eq!(mask(from_start_1 as i64), [1.0, 0.0, 0.0]);
}

#[test]
fn actions_past_an_episodes_end_read_on_into_the_next_stored_episode() {
    // As the original's ring: π's loss, not masked there, sees them.
    let mut buffer = ReplayBuffer::new(layout(), 3, 1.0, None);
    for (steps, marker) in [(2, 5.0), (1, 6.0), (2, 7.0)] {
        buffer.push(episode(steps, marker)).unwrap();
    }
    // Window 1 (episode 0, start 1): its step 1, then episode 1's step 0, then episode 2's step 0.
    let sample = buffer.gather(&[1, 4], 0.4).unwrap();
    let actions: Vec<f32> = sample.actions.iter().map(|a| a[0]).collect();
    assert_eq!(actions, [5.0, 6.0, 7.0]);
    let done: Vec<f32> = sample.done.iter().map(|d| d[0]).collect();
    assert_eq!(done, [1.0, 1.0, 1.0], "past its end the window is done all the same");
    // Window 4 (the newest episode's last step): zeros past it.
    let actions: Vec<f32> = sample.actions.iter().map(|a| a[1]).collect();
    assert_eq!(actions, [7.0, 0.0, 0.0]);
}

#[test]
fn online_buffers_drop_their_oldest_episodes() {
    let mut buffer = ReplayBuffer::new(layout(), 1, 0.6, Some(5));
    for i in 0..4 {
        buffer.push(episode(2, i as f32)).unwrap();
    }
    assert_eq!((buffer.episodes(), buffer.steps()), (2, 4));
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let sample = buffer.sample(50, 0.4, &mut rng).unwrap();
    assert!(sample.actions[0].iter().all(|&a| a >= 2.0), "only the two newest episodes remain");
}

#[test]
fn balanced_batches_mix_offline_and_online_data_by_ratio() {
    let mut offline = ReplayBuffer::new(layout(), 1, 0.6, None);
    let mut online = ReplayBuffer::new(layout(), 1, 0.6, None);
    offline.push(episode(3, 0.0)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let only_offline =
        sample_balanced(Some(&offline), Some(&online), 8, 0.5, 0.4, Device::Cpu, &mut rng).unwrap();
    assert_eq!(
        only_offline.parts.iter().map(|(ids, o)| (ids.len(), *o)).collect::<Vec<_>>(),
        vec![(8, false)]
    );
    online.push(episode(3, 1.0)).unwrap();
    for (ratio, expected) in [
        (0.5, vec![(128, false), (128, true)]),
        (0.25, vec![(64, false), (192, true)]),
        // int(0.3 · 256) = 76, as the original's demo_batch_size (not 77).
        (0.3, vec![(76, false), (180, true)]),
        (0.0, vec![(256, true)]),
    ] {
        let batch =
            sample_balanced(Some(&offline), Some(&online), 256, ratio, 0.4, Device::Cpu, &mut rng)
                .unwrap();
        assert_eq!(
            batch.parts.iter().map(|(ids, o)| (ids.len(), *o)).collect::<Vec<_>>(),
            expected
        );
        let actions = values(&batch.actions.get(0));
        let offline_rows = expected.iter().find(|(_, o)| !o).map_or(0, |p| p.0);
        assert!(
            actions[..offline_rows].iter().all(|&a| a == 0.0)
                && actions[offline_rows..].iter().all(|&a| a == 1.0)
        );
    }
}

#[test]
fn unbalanced_buffers_append_online_episodes_to_the_offline_data_and_sample_them_as_one() {
    // The original's `balanced_sampling: false` (TD-MPC (+offline)): one buffer of
    // max(dataset, buffer_size) steps holding the dataset and then the online episodes.
    let mut offline = ReplayBuffer::new(layout(), 1, 1.0, None);
    for _ in 0..3 {
        offline.push(episode(2, 0.0)).unwrap();
    }
    let mut buffers = Buffers::new(Some(offline), layout(), 1, 1.0, 4, false);
    buffers.push_online(episode(2, 1.0)).unwrap();
    let held = buffers.offline.as_ref().unwrap();
    assert_eq!((held.episodes(), held.steps()), (3, 6), "6 steps held: the oldest left");
    assert_eq!(buffers.online.episodes(), 0, "the online buffer stays empty");
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = buffers.sample(600, 0.5, true, 0.4, Device::Cpu, &mut rng).unwrap();
    assert_eq!(
        batch.parts.iter().map(|(ids, o)| (ids.len(), *o)).collect::<Vec<_>>(),
        [(600, false)]
    );
    // The online episode entered at the buffer's highest priority (all 1): a third of the draws.
    let online_rows = values(&batch.actions.get(0)).iter().filter(|&&a| a == 1.0).count();
    assert!((online_rows as f64 / 600.0 - 1.0 / 3.0).abs() < 0.06, "{online_rows} of 600");
    // Balanced, the same episode goes to the online buffer and batches are split by the ratio.
    let mut offline = ReplayBuffer::new(layout(), 1, 1.0, None);
    offline.push(episode(2, 0.0)).unwrap();
    let mut buffers = Buffers::new(Some(offline), layout(), 1, 1.0, 4, true);
    buffers.push_online(episode(2, 1.0)).unwrap();
    assert_eq!(buffers.online.episodes(), 1);
    let batch = buffers.sample(8, 0.5, true, 0.4, Device::Cpu, &mut rng).unwrap();
    assert_eq!(
        batch.parts.iter().map(|(ids, o)| (ids.len(), *o)).collect::<Vec<_>>(),
        [(4, false), (4, true)]
    );
}

#[test]
fn random_shifts_move_images_by_whole_pixels_within_the_pad() {
    let image = Tensor::arange(64, (Kind::Uint8, Device::Cpu)).reshape([1, 1, 8, 8]);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    assert!(random_shift(&image, 0, &mut rng).equal(&image));
    let shifted = random_shift(&image.repeat([20, 1, 1, 1]), 2, &mut rng);
    assert_eq!(shifted.size(), vec![20, 1, 8, 8]);
    assert_eq!(shifted.kind(), Kind::Uint8);
    for i in 0..20 {
        let centre = shifted.get(i).get(0).get(4).get(4).int64_value(&[]);
        let (row, col) = (centre / 8, centre % 8);
        assert!((2..=6).contains(&row) && (2..=6).contains(&col), "pixel from ({row}, {col})");
    }
    // uint8 images take a one-pass copy; the same draws give what libtorch's replicate padding
    // and crops give (other dtypes), edges included.
    let images = Tensor::randint(256, [30, 3, 11, 9], (Kind::Uint8, Device::Cpu));
    let bytes = random_shift(&images, 4, &mut ChaCha8Rng::seed_from_u64(3));
    let floats = random_shift(&images.to_kind(Kind::Float), 4, &mut ChaCha8Rng::seed_from_u64(3));
    assert!(bytes.equal(&floats.to_kind(Kind::Uint8)));
    assert!(!bytes.equal(&images), "shifted");
    let none = images.narrow(0, 0, 0);
    assert_eq!(random_shift(&none, 4, &mut rng).size(), [0, 3, 11, 9]);
}

#[test]
fn a_policy_prior_keeps_the_planners_search_near_pi() {
    // The toy rewards a (best +1) and π says 0. From the original's start (mean 0, std 2) the
    // planner finds a ≈ 1; from π's sequence with std 0.01 it stays near π.
    let plan = |prior_std: f64| {
        let config = Config {
            num_samples: 256,
            num_elites: 32,
            iterations: 1,
            horizon: 3,
            mixture_coef: 0.0,
            prior_std,
            ..Config::default()
        };
        let mut planner = Planner::new(&config, 0.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        tch::manual_seed(1);
        let obs =
            ObsBatch { state: Some(Tensor::zeros([1, 1], (Kind::Float, Device::Cpu))), rgb: None };
        planner.plan(&Toy, &obs, false, &mut rng)[0]
    };
    let free = plan(0.0);
    assert!(free > 0.8, "the original's start searches the whole action range: {free}");
    let near = plan(0.01);
    assert!(near.abs() < 0.05, "a search started at π with std 0.01 stays near π (0): {near}");
    let bad = Config { prior_std: 3.0, ..Config::default() }.validate().unwrap_err();
    assert!(bad.to_string().contains("prior_std"), "{bad}");
}

#[test]
fn a_models_state_standardisation_is_applied_before_its_encoder_in_any_precision() {
    let config = Config { mlp_dim: 32, enc_dim: 16, ..Config::default() };
    let spec = ObsSpec { state_dim: Some(3), rgb_shape: None };
    tch::manual_seed(0);
    let mut model = Told::new(&spec, 2, &config, Device::Cpu).unwrap();
    model.set_autocast(false);
    let states =
        Tensor::from_slice(&[1.0f32, 10.0, 0.3, 3.0, 30.0, 0.3, 2.0, 50.0, 0.3]).view([3, 3]);
    let norm = StateNorm::of_states(&states);
    // Per feature: mean (2, 30, 0.3); population std (√(2/3), 20·√(2/3), 0 → the floor).
    close(&values(&norm.mean), &[2.0, 30.0, 0.3]);
    let third = (2.0f32 / 3.0).sqrt();
    close(&values(&norm.std), &[third, 20.0 * third, StateNorm::MIN_STD as f32]);
    let raw = ObsBatch { state: Some(states.shallow_clone()), rgb: None };
    let standardised = ObsBatch {
        state: Some((&states - norm.mean.unsqueeze(0)) / norm.std.unsqueeze(0)),
        rgb: None,
    };
    let expected = model.encode(&standardised);
    model.set_state_norm(Some(norm.clone())).unwrap();
    assert!(model.encode(&raw).allclose(&expected, 1e-6, 1e-6, false));
    // The bfloat16 planning copy standardises in float32 too, then encodes in bfloat16.
    let copy = model.copy_in(Kind::BFloat16).unwrap();
    assert!(copy.state_norm().is_some(), "the copy keeps the standardisation");
    let z = copy.encode(&raw).to_kind(Kind::Float);
    assert!(worst_relative(&z, &expected) < 0.05, "{}", worst_relative(&z, &expected));
    let wrong = StateNorm {
        mean: Tensor::zeros([4], (Kind::Float, Device::Cpu)),
        std: Tensor::ones([4], (Kind::Float, Device::Cpu)),
    };
    let error = model.set_state_norm(Some(wrong)).unwrap_err();
    assert!(error.to_string().contains("3 features"), "{error}");
    let zero = StateNorm {
        mean: Tensor::zeros([3], (Kind::Float, Device::Cpu)),
        std: Tensor::from_slice(&[1.0f32, 0.0, 1.0]),
    };
    let error = model.set_state_norm(Some(zero)).unwrap_err();
    assert!(error.to_string().contains("not above 0"), "{error}");
}

#[test]
fn told_has_the_papers_shapes() {
    let config = Config { mlp_dim: 32, ..Config::default() };
    let spec = ObsSpec { state_dim: Some(4), rgb_shape: Some([3, 84, 84]) };
    let model = Told::new(&spec, 4, &config, Device::Cpu).unwrap();
    let obs = ObsBatch {
        state: Some(Tensor::zeros([7, 4], (Kind::Float, Device::Cpu))),
        rgb: Some(Tensor::zeros([7, 3, 84, 84], (Kind::Uint8, Device::Cpu))),
    };
    let z = model.encode(&obs);
    assert_eq!(z.size(), vec![7, 50]);
    let a = Tensor::zeros([7, 4], (Kind::Float, Device::Cpu));
    let (next, reward) = model.next(&z, &a);
    assert_eq!((next.size(), reward.size()), (vec![7, 50], vec![7, 1]));
    assert_eq!(model.q_all(&z, &a).size(), vec![5, 7, 1]);
    assert_eq!(model.v(&z).size(), vec![7, 1]);
    let pi = model.pi(&z);
    assert_eq!(pi.size(), vec![7, 4]);
    assert!(values(&pi).iter().all(|a| a.abs() <= 1.0));
    // Reward and Q start at zero (zero-initialised last layers).
    assert!(values(&reward).iter().all(|&r| r == 0.0));
    assert!(values(&model.q_all(&z, &a)).iter().all(|&q| q == 0.0));
}

#[test]
fn chosen_q_heads_are_those_of_the_whole_ensemble() {
    let config = Config { mlp_dim: 32, ..Config::default() };
    let model =
        Told::new(&ObsSpec { state_dim: Some(4), rgb_shape: None }, 4, &config, Device::Cpu)
            .unwrap();
    tch::no_grad(|| {
        for (name, mut v) in model.vs.variables() {
            if name.starts_with("q.") {
                v.copy_(&(v.randn_like() * 0.3));
            }
        }
    });
    let z = Tensor::randn([64, 50], (Kind::Float, Device::Cpu));
    let a = Tensor::rand([64, 4], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let all = model.q_all(&z, &a);
    close(
        &values(&model.q_heads(&z, &a, &[3, 1])),
        &values(&Tensor::stack(&[all.get(3), all.get(1)], 0)),
    );
    // q_min draws its pair as random_pair does: the same draws from the same seed.
    let (mut rng, mut same_draws) = (ChaCha8Rng::seed_from_u64(1), ChaCha8Rng::seed_from_u64(1));
    let mut pairs = std::collections::BTreeSet::new();
    for _ in 0..100 {
        let [i, j] = fowm_agent::model::random_pair(5, &mut same_draws);
        assert_ne!(i, j);
        close(&values(&model.q_min(&z, &a, &mut rng)), &values(&all.get(i).min_other(&all.get(j))));
        pairs.insert((i.min(j), i.max(j)));
    }
    assert_eq!(pairs.len(), 10, "every pair of heads gets chosen");
}

#[test]
fn mish_matches_libtorchs_and_stays_finite() {
    let x = Tensor::from_slice(&[-30.0f32, -2.0, -0.5, 0.0, 0.5, 2.0, 19.0, 25.0, 100.0])
        .set_requires_grad(true);
    let ours = fowm_agent::kernels::composed_mish(&x);
    let reference = x.mish();
    close(&values(&ours), &values(&reference));
    ours.sum(Kind::Float).backward();
    let grad = values(&x.grad());
    assert!(grad.iter().all(|g| g.is_finite()), "{grad:?}");
    assert!((grad[8] - 1.0).abs() < 1e-5 && (grad[3] - 0.6).abs() < 1e-5, "{grad:?}");
    // The bfloat16 form (one exp) is the same function, to bfloat16's precision.
    let bf16 = fowm_agent::kernels::composed_mish(&x.detach().to_kind(Kind::BFloat16))
        .to_kind(Kind::Float);
    for (b, r) in values(&bf16).iter().zip(values(&reference)) {
        assert!((b - r).abs() <= 0.01 * r.abs().max(1.0), "bf16 mish {b} vs {r}");
    }
}

#[test]
fn one_pass_mish_and_its_gradient_match_libtorch_everywhere() {
    // 200 001 points over [−100, 100].
    let x = Tensor::linspace(-100.0, 100.0, 200_001, (Kind::Float, Device::Cpu))
        .set_requires_grad(true);
    let ours = fowm_agent::kernels::mish(&x).unwrap();
    ours.sum(Kind::Float).backward();
    let (ours, our_grad) = (values(&ours), values(&x.grad()));
    let exact = x.detach().to_kind(Kind::Double).set_requires_grad(true);
    let reference = exact.mish();
    reference.sum(Kind::Double).backward();
    let (reference, reference_grad) = (values(&reference), values(&exact.grad()));
    let worst = |a: &[f32], b: &[f32]| {
        a.iter().zip(b).map(|(a, b)| (a - b).abs() / b.abs().max(1.0)).fold(0f32, f32::max)
    };
    assert!(
        worst(&ours, &reference) < 2e-6,
        "mish is off by {} (relative)",
        worst(&ours, &reference)
    );
    assert!(
        worst(&our_grad, &reference_grad) < 2e-6,
        "mish' is off by {} (relative)",
        worst(&our_grad, &reference_grad)
    );
    // Without gradients, the same values; a small tensor agrees with a large one.
    let plain = values(&tch::no_grad(|| fowm_agent::kernels::mish(&x).unwrap()));
    assert!(worst(&plain, &reference) < 2e-6);
    let few = values(&fowm_agent::kernels::mish(&x.detach().narrow(0, 150_000, 100)).unwrap());
    assert_eq!(few, plain[150_000..150_100].to_vec());
    let extremes = Tensor::from_slice(&[f32::MAX, -f32::MAX, 1e30, -1e30]).set_requires_grad(true);
    let y = fowm_agent::kernels::mish(&extremes).unwrap();
    y.sum(Kind::Float).backward();
    assert_eq!(values(&y)[2..], [1e30, -0.0]);
    assert!(
        values(&extremes.grad()).iter().all(|g| g.is_finite()),
        "{:?}",
        values(&extremes.grad())
    );
    // bfloat16: the float32 result rounded to nearest even, as libtorch rounds.
    let half = x.detach().to_kind(Kind::BFloat16);
    let via_float =
        fowm_agent::kernels::mish(&half.to_kind(Kind::Float)).unwrap().to_kind(Kind::BFloat16);
    assert!(fowm_agent::kernels::mish(&half).unwrap().equal(&via_float));
    assert!(
        fowm_agent::kernels::mish(&half.set_requires_grad(true)).is_none(),
        "bfloat16 with gradients is left to libtorch"
    );
    assert_eq!(
        fowm_agent::kernels::mish(&Tensor::zeros([0, 3], (Kind::Float, Device::Cpu)))
            .unwrap()
            .size(),
        [0, 3]
    );
}

#[test]
fn autocast_matches_float32_to_bfloat16_precision_and_trains_float32_weights() {
    tch::manual_seed(3);
    let spec = ObsSpec { state_dim: Some(6), rgb_shape: Some([3, 40, 40]) };
    let config =
        Config { mlp_dim: 64, latent_dim: 16, enc_dim: 32, num_channels: 8, ..Config::default() };
    let mut exact = Told::new(&spec, 3, &config, Device::Cpu).unwrap();
    exact.set_autocast(false);
    let mut mixed = Told::new(&spec, 3, &config, Device::Cpu).unwrap();
    exact.copy_weights_into(&mut mixed);
    mixed.set_autocast(true);
    let obs = ObsBatch {
        state: Some(Tensor::rand([8, 6], (Kind::Float, Device::Cpu))),
        rgb: Some(Tensor::randint(256, [8, 3, 40, 40], (Kind::Uint8, Device::Cpu))),
    };
    let (z_exact, z_mixed) = (exact.encode(&obs), mixed.encode(&obs));
    assert_eq!(z_mixed.kind(), Kind::Float);
    let a = Tensor::rand([8, 3], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let (next_exact, next_mixed) = (exact.next(&z_exact, &a).0, mixed.next(&z_exact, &a).0);
    for (x, y) in [(&z_exact, &z_mixed), (&next_exact, &next_mixed)] {
        let error = (x - y).abs().max().double_value(&[]);
        let scale = x.abs().max().double_value(&[]);
        assert!(
            error <= 0.03 * scale,
            "bfloat16 autocast is off by {error} on values up to {scale}"
        );
    }
    // The planner's bfloat16 copy computes in bfloat16 throughout, autocast or not.
    let planner_copy = mixed.copy_in(Kind::BFloat16).unwrap();
    let z_copy = planner_copy.encode(&obs);
    assert_eq!(z_copy.kind(), Kind::BFloat16);
    assert_eq!(planner_copy.q_all(&z_copy, &a).size(), [config.num_q as i64, 8, 1]);
    // Gradients reach the float32 weights through the casts.
    mixed.pi(&z_mixed).sum(Kind::Float).backward();
    let (grads, kinds): (Vec<bool>, Vec<Kind>) =
        mixed.split_variables().0.iter().map(|(_, v)| (v.grad().defined(), v.kind())).unzip();
    assert!(grads.iter().any(|&g| g), "no gradient reached the weights");
    assert!(kinds.iter().all(|&k| k == Kind::Float));
}

#[test]
fn adam_steps_as_the_formula_on_both_paths() {
    // Contiguous float32 takes the one-pass kernel; a transposed (strided) parameter the
    // libtorch ops. Both must follow Adam with clipping, computed here in float64.
    let start = [0.5f64, -1.0, 2.0, 0.25, -0.75, 1.5];
    let grads = [
        [3.0f64, -4.0, 0.5, 1.0, -2.0, 0.0],
        [0.1, 0.2, -0.3, 0.4, -0.5, 0.6],
        [-1.0, 1.0, -1.0, 1.0, -1.0, 1.0],
    ];
    let (lr, max_norm) = (0.01, 2.0);
    let mut expected = start.to_vec();
    let (mut m, mut v) = (vec![0.0; 6], vec![0.0; 6]);
    for (t, g) in grads.iter().enumerate() {
        let norm = g.iter().map(|x| x * x).sum::<f64>().sqrt();
        let scale = if norm > max_norm { max_norm / (norm + 1e-6) } else { 1.0 };
        let step = t as i32 + 1;
        for j in 0..6 {
            let g = g[j] * scale;
            m[j] = 0.9 * m[j] + 0.1 * g;
            v[j] = 0.999 * v[j] + 0.001 * g * g;
            expected[j] -= lr * (m[j] / (1.0 - 0.9f64.powi(step)))
                / ((v[j] / (1.0 - 0.999f64.powi(step))).sqrt() + 1e-8);
        }
    }
    let floats = |x: &[f64]| x.iter().map(|&v| v as f32).collect::<Vec<_>>();
    for strided in [false, true] {
        // Strided: the transposed view of [3, 2] storage; element (i, j) is start[2j + i].
        let storage = |x: &[f64]| Tensor::from_slice(&floats(x)).reshape([3, 2]);
        let param =
            if strided { storage(&start).tr() } else { storage(&start) }.set_requires_grad(true);
        assert_eq!(param.is_contiguous(), !strided);
        let mut adam = fowm_agent::Adam::new(vec![("p".into(), param.shallow_clone())], lr);
        for g in &grads {
            adam.zero_grad();
            let g_tensor = if strided { storage(g).tr() } else { storage(g) };
            (&param * &g_tensor).sum(Kind::Float).backward();
            let norm = adam.step(max_norm);
            assert!((norm - g.iter().map(|x| x * x).sum::<f64>().sqrt()).abs() < 1e-5, "{norm}");
        }
        let got = values(&if strided { param.tr() } else { param.shallow_clone() });
        let want = floats(&expected);
        close(&got, &want);
    }
}

/// The layer tail composed of libtorch's ops, in float64: bias, LayerNorm with gain and shift,
/// activation.
fn composed_tail(
    x: &Tensor,
    bias: &Tensor,
    norm: Option<(&Tensor, &Tensor)>,
    activation: Option<fowm_agent::kernels::Activation>,
) -> Tensor {
    use fowm_agent::kernels::Activation;
    let double = |t: &Tensor| t.to_kind(Kind::Double);
    let y = double(x) + double(bias);
    let width = *y.size().last().unwrap();
    let y = match norm {
        Some((gain, shift)) => double(shift).addcmul(
            &y.layer_norm([width], None::<Tensor>, None::<Tensor>, 1e-5, false),
            &double(gain),
        ),
        None => y,
    };
    match activation {
        None => y,
        Some(Activation::Mish) => y.mish(),
        Some(Activation::Tanh) => y.tanh(),
        Some(Activation::Sigmoid) => y.sigmoid(),
        Some(Activation::Elu) => y.elu(),
    }
}

#[test]
fn one_pass_layer_tails_match_libtorchs_composed_ops() {
    use fowm_agent::kernels::{bias_norm_act, Activation};
    tch::manual_seed(11);
    let activations = [
        None,
        Some(Activation::Mish),
        Some(Activation::Tanh),
        Some(Activation::Sigmoid),
        Some(Activation::Elu),
    ];
    // A plain MLP's [B, W] with [W] parameters, and an ensemble's [heads, B, W] with
    // [heads, 1, W]; widths that are and are not multiples of 16; large enough to run in parts.
    let shapes: [(&[i64], &[i64]); 4] = [
        (&[7, 50], &[50]),
        (&[300, 512], &[512]),
        (&[5, 70, 512], &[5, 1, 512]),
        (&[3, 4, 1], &[3, 1, 1]),
    ];
    for (shape, parameters) in shapes {
        // Inputs over the activations' whole range, edges included: tiny, zero, large.
        let x = Tensor::randn(shape, (Kind::Float, Device::Cpu)) * 4.0;
        let _ = x.get(0).fill_(0.0);
        let _ = x.get(1).fill_(1e-3);
        let bias = Tensor::randn(parameters, (Kind::Float, Device::Cpu));
        let gain = Tensor::rand(parameters, (Kind::Float, Device::Cpu)) + 0.5;
        let shift = Tensor::randn(parameters, (Kind::Float, Device::Cpu)) * 0.1;
        for activation in activations {
            for norm in [None, Some((&gain, &shift))] {
                let reference = values(&composed_tail(&x, &bias, norm, activation));
                let ours = values(&bias_norm_act(&x, &bias, norm, activation).unwrap());
                let worst = ours
                    .iter()
                    .zip(&reference)
                    .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
                    .fold(0f32, f32::max);
                assert!(
                    worst < 3e-6,
                    "{shape:?} {activation:?} norm {}: off by {worst}",
                    norm.is_some()
                );
                // bfloat16 in and out: within bfloat16's rounding of the float32 result.
                let half = |t: &Tensor| t.to_kind(Kind::BFloat16);
                let norm_half = norm.map(|(g, s)| (half(g), half(s)));
                let ours = bias_norm_act(
                    &half(&x),
                    &half(&bias),
                    norm_half.as_ref().map(|(g, s)| (g, s)),
                    activation,
                )
                .unwrap();
                assert_eq!(ours.kind(), Kind::BFloat16);
                let reference = values(&composed_tail(
                    &half(&x),
                    &half(&bias),
                    norm_half.as_ref().map(|(g, s)| (g, s)),
                    activation,
                ));
                for (a, b) in values(&ours).iter().zip(&reference) {
                    assert!(
                        (a - b).abs() <= 0.008 * b.abs().max(1.0),
                        "bf16 {activation:?}: {a} vs {b}"
                    );
                }
            }
        }
    }
    // Extremes stay finite and saturate as the functions do, in rows of 5 (portable loops) and
    // of 16 (the AVX-512 rows where the CPU has them).
    for repeats in [1, 16] {
        let extremes = t(&[1e30, -1e30, 90.0, -90.0, 0.0]).repeat([repeats]).reshape([repeats, 5]);
        let extremes = extremes.tr().reshape([-1, 16.min(5 * repeats)]);
        let width = extremes.size()[1];
        let zero = Tensor::zeros([width], (Kind::Float, Device::Cpu));
        for (activation, expected) in [
            (Activation::Tanh, [1.0, -1.0, 1.0, -1.0, 0.0]),
            (Activation::Sigmoid, [1.0, 0.0, 1.0, 0.0, 0.5]),
            (Activation::Elu, [1e30, -1.0, 90.0, -1.0, 0.0]),
            (Activation::Mish, [1e30, -0.0, 90.0, -0.0, 0.0]),
        ] {
            let y = bias_norm_act(&extremes, &zero, None, Some(activation)).unwrap();
            let expected = t(&expected).repeat_interleave_self_int(repeats, None, None);
            for (a, b) in values(&y).iter().zip(values(&expected)) {
                assert!(
                    (a - b).abs() <= 1e-6 * b.abs().max(1.0),
                    "{activation:?} {width}: {a} vs {b}"
                );
            }
        }
    }
    // Products that need gradients, other dtypes and parameters that do not fit are left to
    // libtorch.
    let tracked = Tensor::randn([4, 8], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let bias = Tensor::zeros([8], (Kind::Float, Device::Cpu));
    assert!(bias_norm_act(&(&tracked * 1.0), &bias, None, Some(Activation::Tanh)).is_none());
    assert!(tch::no_grad(|| bias_norm_act(&(&tracked * 1.0), &bias, None, None)).is_some());
    assert!(bias_norm_act(&tracked.detach().to_kind(Kind::Double), &bias, None, None).is_none());
    assert!(bias_norm_act(
        &tracked.detach(),
        &Tensor::zeros([3], (Kind::Float, Device::Cpu)),
        None,
        None
    )
    .is_none());
}

/// The largest |a − b| / max(1, |b|) over two tensors.
fn worst_relative(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.size(), b.size());
    values(a)
        .iter()
        .zip(values(b))
        .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
        .fold(0.0, f32::max)
}

#[test]
fn the_fused_planning_step_computes_what_the_networks_do() {
    tch::manual_seed(5);
    // 512 wide: the AVX-512 rows where the CPU has them; 40: the portable loops.
    for (mlp_dim, latent_dim) in [(512, 50), (40, 7)] {
        let config = Config { mlp_dim, latent_dim, enc_dim: 32, ..Config::default() };
        let spec = ObsSpec { state_dim: Some(6), rgb_shape: None };
        let mut model = Told::new(&spec, 4, &config, Device::Cpu).unwrap();
        model.set_autocast(false);
        // Every weight moved off its initialisation (the reward's and Q's last layers start at 0).
        tch::no_grad(|| {
            for (_, mut v) in model.vs.variables() {
                let _ = v.g_add_(&(v.randn_like() * 0.05));
            }
        });
        let z = Tensor::rand([300, latent_dim], (Kind::Float, Device::Cpu));
        let a = Tensor::rand([300, 4], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let half = model.copy_in(Kind::BFloat16).unwrap();
        let mut mixed = Told::new(&spec, 4, &config, Device::Cpu).unwrap();
        model.copy_weights_into(&mut mixed);
        mixed.set_autocast(true);
        // float32: to float32 rounding; bfloat16 and autocast: to bfloat16's (the fused step
        // keeps R and Q's last dot products in float32, the networks round them).
        for (name, model, tolerance) in
            [("fp32", &model, 2e-5), ("bf16", &half, 0.02), ("autocast", &mixed, 0.02)]
        {
            let step = model.fused_step(true, true).expect("a CPU model of TOLD's shape");
            let out = step.run(&z, &a);
            let (next, reward) = tch::no_grad(|| model.next(&z, &a));
            let qs = tch::no_grad(|| model.q_all(&z, &a));
            let next_fused = out.next.unwrap();
            assert_eq!(next_fused.kind(), next.kind(), "{name}: d's precision");
            for (what, ours, theirs) in [
                ("d", &next_fused, &next),
                ("R", &out.reward.unwrap(), &reward),
                ("Q", &out.qs.unwrap(), &qs),
            ] {
                let worst = worst_relative(ours, theirs);
                assert!(worst < tolerance, "{name} {mlp_dim}: {what} off by {worst}");
            }
            // The Q heads alone (the horizon's end), and d and R alone (λ = 0).
            let q_only = model.fused_step(false, true).unwrap().run(&z, &a);
            assert!(q_only.next.is_none() && q_only.reward.is_none());
            assert!(worst_relative(&q_only.qs.unwrap(), &qs) < tolerance, "{name}: Q alone");
            let d_only = model.fused_step(true, false).unwrap().run(&z, &a);
            assert!(d_only.qs.is_none());
            assert!(worst_relative(&d_only.reward.unwrap(), &reward) < tolerance, "{name}: R");
            // No rows: empty results, as the networks give.
            let empty = step.run(&z.narrow(0, 0, 0), &a.narrow(0, 0, 0));
            assert_eq!(empty.next.unwrap().size(), [0, latent_dim]);
            assert_eq!(empty.qs.unwrap().size(), [5, 0, 1]);
        }
    }
}

#[test]
fn in_place_relu_matches_libtorchs_on_dense_tensors_and_leaves_the_rest() {
    use fowm_agent::kernels::relu_owned;
    let specials = t(&[f32::NAN, -0.0, 0.0, f32::NEG_INFINITY, f32::INFINITY, -1e-30, 1e-30, -3.5]);
    for kind in [Kind::Float, Kind::BFloat16] {
        // Channels-last strides (the encoder's activations), large enough to run in parts.
        let x = (Tensor::randn([8, 32, 39, 39], (Kind::Float, Device::Cpu)) * 3.0).to_kind(kind);
        let x = x.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2]);
        let expected = x.relu();
        let x = relu_owned(x).expect("handled");
        assert!(x.equal(&expected), "{kind:?}");
        let edges = specials.to_kind(kind);
        let expected = edges.relu();
        let edges = relu_owned(edges).expect("handled");
        let (ours, theirs) = (values(&edges), values(&expected));
        assert!(ours[0].is_nan() && theirs[0].is_nan(), "NaN stays NaN");
        assert_eq!(&ours[1..], &theirs[1..], "{kind:?}");
    }
    // Not dense (a strided view), needing gradients, or another dtype: given back untouched.
    let x = Tensor::randn([6, 6], (Kind::Float, Device::Cpu));
    let strided = x.slice(1, 0, 6, 2);
    let given_back = relu_owned(strided.shallow_clone()).expect_err("a strided view");
    assert!(given_back.equal(&strided));
    assert!(relu_owned(x.shallow_clone().set_requires_grad(true)).is_err());
    assert!(relu_owned(x.to_kind(Kind::Double)).is_err());
}

#[test]
fn pixels_scale_to_channels_last_as_libtorchs_ops_do() {
    use fowm_agent::kernels::scaled_pixels_channels_last;
    let pixels = Tensor::randint(256, [20, 3, 84, 84], (Kind::Uint8, Device::Cpu));
    let _ = pixels.get(0).fill_(255);
    let _ = pixels.get(1).fill_(0);
    for kind in [Kind::Float, Kind::BFloat16] {
        let ours = scaled_pixels_channels_last(&pixels, kind).unwrap();
        let theirs =
            pixels.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2]).to_kind(kind) / 255.0;
        assert_eq!(ours.kind(), kind);
        assert_eq!(ours.size(), theirs.size());
        assert_eq!(ours.stride(), theirs.stride(), "channels-last strides");
        assert!(ours.equal(&theirs), "{kind:?}: bit for bit");
    }
    assert!(scaled_pixels_channels_last(&pixels.to_kind(Kind::Float), Kind::Float).is_none());
    assert!(scaled_pixels_channels_last(&pixels, Kind::Double).is_none());
}
