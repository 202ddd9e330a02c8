//! Parity with the authors' code (fyhMer/fowm `TOLD`/`TDMPC`), term by term, in float32.
//!
//! `tests/fixtures/parity.safetensors` holds what the original computes (made by
//! `scripts/parity/make_fixture.py --reference PATH`, see scripts/parity/README.md): its initial
//! weights, one fixed batch, every loss term, the gradient norm, the priorities and the weights
//! of model and target after 1 and 3 updates, the value estimates of fixed action sequences with
//! λ = 0 and λ = 1, one planner iteration from fixed samples, and three whole `plan()` calls. The
//! original's random draws (Q-head pairs, normal noise, the final elite) are recorded and replayed
//! here ([`RecordedPairs`], [`RecordedDraws`]). Both cases: rgb + state, and state only. Then
//! the reference's replay buffer and shifts, and a trained model's balanced updates from two
//! buffers (`balanced_updates_of_a_trained_model_match_the_original`).
//!
//! The production paths under test: `Learner::update_with` (world model, V and π updates, target
//! EMA, priorities), `Told::encode`, `Planner::estimate_value`, `Planner::refit` and the whole
//! `Planner::plan` (with its fused steps) in float32.

use fowm_agent::learner::{Learner, Method, UpdateMetrics};
use fowm_agent::model::{ensemble_std, ObsBatch, ObsSpec, RecordedPairs, Told};
use fowm_agent::planner::{Planner, RecordedDraws};
use fowm_agent::replay::{
    shift_images, Batch, Buffers, Layout, ReplayBuffer, SampleId, StoredEpisode,
};
use fowm_agent::Config;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use tch::{Device, Kind, Tensor};

/// Relative tolerance of every comparison: |ours − original| ≤ TOLERANCE · max(|original|, 1).
const TOLERANCE: f64 = 1e-5;

/// bfloat16's bounds ([`bfloat16_stays_within_float32s_own_noise`]): the largest share of
/// float32's own spread (another batch order for updates, other draws for plans) that
/// bfloat16's distance from the reference may reach.
const BF16_UPDATE_SHARE: f64 = 0.25;
const BF16_PLAN_SHARE: f64 = 0.35;

struct Fixture {
    tensors: HashMap<String, Tensor>,
    config: serde_json::Value,
    /// The whole of parity.json.
    meta: serde_json::Value,
}

fn fixture() -> Fixture {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures");
    let tensors = Tensor::read_safetensors(dir.join("parity.safetensors"))
        .expect("tests/fixtures/parity.safetensors (make parity REF=... writes it)")
        .into_iter()
        .collect();
    let text =
        std::fs::read_to_string(dir.join("parity.json")).expect("tests/fixtures/parity.json");
    let json: serde_json::Value = serde_json::from_str(&text).expect("parity.json parses");
    Fixture { tensors, config: json["config"].clone(), meta: json }
}

impl Fixture {
    fn get(&self, name: &str) -> &Tensor {
        self.tensors.get(name).unwrap_or_else(|| panic!("the fixture lacks {name}"))
    }

    fn pairs(&self, name: &str) -> RecordedPairs {
        let rows = Vec::<i64>::try_from(self.get(name).reshape([-1])).unwrap();
        RecordedPairs(rows.chunks(2).map(|p| [p[0], p[1]]).collect())
    }

    /// Our config with the fixture's values (float32, no bf16, no random shift).
    fn agent_config(&self) -> Config {
        self.agent_config_with(&[])
    }

    /// [`Fixture::agent_config`] with `extra` `key=value` settings on top.
    fn agent_config_with(&self, extra: &[String]) -> Config {
        config_from(&self.config, extra)
    }
}

/// Our config with the values of the fixture's config `c` (float32, no bf16, no random shift)
/// and `extra` `key=value` settings on top.
fn config_from(c: &serde_json::Value, extra: &[String]) -> Config {
    let keys = [
        "latent_dim",
        "mlp_dim",
        "enc_dim",
        "num_channels",
        "img_size",
        "num_q",
        "horizon",
        "batch_size",
        "rho",
        "discount",
        "consistency_coef",
        "reward_coef",
        "value_coef",
        "lr",
        "grad_clip_norm",
        "tau",
        "update_freq",
        "expectile",
        "A_scaling",
        "uncertainty_cost",
        "min_std",
        "max_std",
        "temperature",
        "momentum",
        "num_samples",
        "num_elites",
        "mixture_coef",
        "iterations",
    ];
    let mut sets: Vec<String> = keys.iter().map(|k| format!("{k}={}", c[k])).collect();
    sets.extend(["update_bf16=false", "planner_bf16=false", "shift_pad=0"].map(String::from));
    sets.extend(extra.iter().cloned());
    Config::resolve("xarm/reach", Method::Fowm, None, &sets).expect("the fixture's config")
}

/// Where an original parameter lives in ours: a variable, or one head of an ensemble variable
/// (stored [heads, in, out], so a Linear weight is transposed).
enum Place {
    Whole(String),
    Head { name: String, head: i64, transpose: bool },
}

/// Our place of the original's parameter `name` (a `state_dict` key).
fn place(name: &str) -> Place {
    let (module, leaf) = name.rsplit_once('.').unwrap();
    let linear_or_norm = |prefix: &str, index: &str, table: &[(&str, &str)]| {
        let (_, ours) = table.iter().find(|(i, _)| *i == index).unwrap_or_else(|| panic!("{name}"));
        Place::Whole(format!("{prefix}.{ours}.{leaf}"))
    };
    let mish_mlp = [("0", "fc0"), ("1", "ln0"), ("3", "fc1"), ("4", "ln1"), ("6", "fc2")];
    let value_head = [("0", "fc0"), ("1", "ln0"), ("3", "fc1"), ("5", "fc2")];
    let state_encoder = [("0", "fc0"), ("2", "fc1"), ("3", "ln1")];
    let parts: Vec<&str> = module.split('.').collect();
    match parts.as_slice() {
        ["_encoder", i] | ["_encoder", "choices", "state", i] => {
            linear_or_norm("encoder_state", i, &state_encoder)
        }
        ["_encoder", "choices", "rgb", "conv", i] => linear_or_norm(
            "encoder_rgb",
            i,
            &[
                ("1", "conv0"),
                ("3", "conv1"),
                ("5", "conv2"),
                ("7", "conv3"),
                ("10", "out"),
                ("11", "ln"),
            ],
        ),
        ["_dynamics", "0", i] => linear_or_norm("dynamics", i, &mish_mlp),
        ["_dynamics", "1"] => Place::Whole(format!("dynamics.ln2.{leaf}")),
        ["_reward", i] => linear_or_norm("reward", i, &mish_mlp),
        ["_pi", i] => linear_or_norm("pi", i, &mish_mlp),
        ["_V", i] => linear_or_norm("v", i, &value_head),
        ["_Qs", head, i] => {
            let head = head.parse().unwrap();
            let (layer, norm) = match *i {
                "0" => (0, false),
                "1" => (0, true),
                "3" => (1, false),
                "5" => (2, false),
                other => panic!("{name}: layer {other}"),
            };
            let part = match (norm, leaf) {
                (false, "weight") => "weight",
                (false, _) => "bias",
                (true, "weight") => "norm_gain",
                (true, _) => "norm_shift",
            };
            Place::Head {
                name: format!("q.layer{layer}.{part}"),
                head,
                transpose: !norm && leaf == "weight",
            }
        }
        _ => panic!("no place for the original's {name}"),
    }
}

/// The original parameters in the fixture under `prefix` (e.g. `state/init/model/`).
fn originals<'a>(f: &'a Fixture, prefix: &'a str) -> BTreeMap<&'a str, &'a Tensor> {
    f.tensors.iter().filter_map(|(k, t)| k.strip_prefix(prefix).map(|name| (name, t))).collect()
}

/// Our value of the original's parameter `name`, in the original's shape.
fn ours(model: &Told, name: &str) -> Tensor {
    let variables = model.vs.variables();
    match place(name) {
        Place::Whole(n) => variables[&n].shallow_clone(),
        Place::Head { name: n, head, transpose } => {
            let t = variables[&n].get(head);
            if transpose {
                t.tr()
            } else {
                t.reshape([-1])
            }
        }
    }
}

/// Loads the original parameters under `prefix` into `model`; every variable must be covered.
fn load(model: &mut Told, f: &Fixture, prefix: &str) {
    let variables = model.vs.variables();
    let mut covered = 0;
    tch::no_grad(|| {
        for (name, value) in originals(f, prefix) {
            let mut target = match place(name) {
                Place::Whole(n) => variables[&n].shallow_clone(),
                Place::Head { name: n, head, .. } => variables[&n].get(head),
            };
            let value = match place(name) {
                Place::Head { transpose: true, .. } => value.tr(),
                _ => value.shallow_clone(),
            };
            target.copy_(&value.reshape(target.size()));
            covered += value.numel();
        }
    });
    let total: usize = variables.values().map(Tensor::numel).sum();
    assert_eq!(covered, total, "the original's parameters cover all of ours");
}

/// max |ours − original| / max(|original|, 1), elementwise.
fn relative_error(ours: &Tensor, original: &Tensor) -> f64 {
    let (a, b) = (ours.to_kind(Kind::Double), original.to_kind(Kind::Double).reshape(ours.size()));
    ((&a - &b).abs() / b.abs().clamp_min(1.0)).max().double_value(&[])
}

thread_local! {
    /// The largest relative error this test has seen, and where.
    static WORST: std::cell::RefCell<(f64, String)> = const { std::cell::RefCell::new((0.0, String::new())) };
}

fn assert_close(what: &str, ours: &Tensor, original: &Tensor) {
    let error = relative_error(ours, original);
    assert!(error <= TOLERANCE, "{what}: relative error {error:.3e} > {TOLERANCE:e}");
    WORST.with_borrow_mut(|worst| {
        if error >= worst.0 {
            *worst = (error, what.to_owned());
        }
    });
}

/// Prints the largest relative error of the test (run with --nocapture to see it).
fn report(test: &str) {
    WORST.with_borrow(|(error, what)| {
        eprintln!("{test}: largest relative error {error:.2e} ({what})")
    });
}

/// The fixture's batch as ours: observations at t = 0..=H, the original's `mask` as terminal
/// flags (1 − mask) and its `done` as episode ends.
fn batch(f: &Fixture, case: &str) -> Batch {
    let b = |name: &str| f.get(&format!("{case}/batch/{name}")).shallow_clone();
    let has_rgb = case == "all";
    let next_state = b("next_obs/state");
    let next_rgb = has_rgb.then(|| b("next_obs/rgb"));
    let mut obs =
        vec![ObsBatch { state: Some(b("obs/state")), rgb: has_rgb.then(|| b("obs/rgb")) }];
    for t in 0..next_state.size()[0] {
        obs.push(ObsBatch {
            state: Some(next_state.get(t)),
            rgb: next_rgb.as_ref().map(|r| r.get(t)),
        });
    }
    Batch {
        obs,
        actions: b("action"),
        rewards: b("reward"),
        terminated: b("mask") * -1.0 + 1.0,
        done: b("done"),
        weights: b("weights").view([-1, 1]),
        parts: Vec::new(),
    }
}

/// A learner with the original's initial weights in model and target.
fn learner(f: &Fixture, case: &str) -> Learner {
    let config = f.agent_config();
    let rgb = (case == "all").then(|| {
        let side = f.config["img_size"].as_i64().unwrap();
        [3, side, side]
    });
    let spec = ObsSpec { state_dim: Some(6), rgb_shape: rgb };
    let action_dim = f.config["action_dim"].as_i64().unwrap();
    let mut model = Told::new(&spec, action_dim, &config, Device::Cpu).unwrap();
    let mut target = Told::new(&spec, action_dim, &config, Device::Cpu).unwrap();
    let prefix = format!("{case}/init/model/");
    load(&mut model, f, &prefix);
    load(&mut target, f, &prefix);
    Learner::new(Method::Fowm, config, model, target, 0)
}

fn scalar(t: &Tensor) -> Tensor {
    t.reshape([1]).to_kind(Kind::Double)
}

/// Each loss term and the gradient norm of an update against the original's under `at`.
fn assert_metrics_match(f: &Fixture, at: &str, metrics: &UpdateMetrics) {
    let metric = |name: &str| scalar(f.get(&format!("{at}/metrics/{name}")));
    for (name, ours) in [
        ("consistency_loss", metrics.consistency_loss),
        ("reward_loss", metrics.reward_loss),
        ("Q_value_loss", metrics.value_loss),
        ("V_value_loss", metrics.v_loss),
        ("pi_loss", metrics.pi_loss),
        ("grad_norm", metrics.grad_norm),
    ] {
        assert_close(&format!("{at} {name}"), &Tensor::from_slice(&[ours]), &metric(name));
    }
}

fn updates_match(case: &str) {
    let f = fixture();
    let mut learner = learner(&f, case);
    let batch = batch(&f, case);
    for u in 1..=3 {
        let at = format!("{case}/update{u}");
        let mut pairs = f.pairs(&format!("{at}/q_pairs"));
        let (metrics, priorities) = learner.update_with(&batch, &mut pairs);
        assert!(pairs.0.is_empty(), "{at}: every recorded head pair is used");
        assert_metrics_match(&f, &at, &metrics);
        assert_close(
            &format!("{at} priorities"),
            &Tensor::from_slice(&priorities),
            f.get(&format!("{at}/priorities")),
        );
        if u == 1 || u == 3 {
            for (role, model) in [("model", &learner.model), ("target", &learner.target)] {
                let prefix = format!("{case}/after{u}/{role}/");
                for (name, original) in originals(&f, &prefix) {
                    assert_close(&format!("{prefix}{name}"), &ours(model, name), original);
                }
            }
        }
    }
}

/// The model with the weights the value and planner parts of the fixture use.
fn trained_model(f: &Fixture, case: &str) -> Told {
    let mut learner = learner(f, case);
    load(&mut learner.model, f, &format!("{case}/after3/model/"));
    learner.model
}

/// A planner with λ = `uncertainty_cost` and π noise of std `min_std`.
fn planner(f: &Fixture, uncertainty_cost: f64, min_std: f64) -> Planner {
    let mut planner = Planner::new(&f.agent_config(), uncertainty_cost);
    planner.min_std = min_std;
    planner
}

fn values_match(case: &str) {
    let f = fixture();
    let model = trained_model(&f, case);
    let (z, actions) = (f.get(&format!("{case}/value/z")), f.get(&format!("{case}/value/actions")));
    let obs = batch(&f, case).obs.swap_remove(0);
    assert_close(&format!("{case} z = h(obs)"), &model.encode(&obs), z);
    // The ensemble's std at each step of the fixed sequences, and at π's action after them.
    let mut latent = z.shallow_clone();
    for t in 0..=actions.size()[0] {
        let a = if t < actions.size()[0] { actions.get(t) } else { model.pi(&latent) };
        let expected = f.get(&format!("{case}/value/uncertainty")).get(t);
        assert_close(&format!("{case} u_{t}"), &ensemble_std(&model.q_all(&latent, &a)), &expected);
        latent = model.next(&latent, &a).0;
    }
    for lambda in [0, 1] {
        // The fixture's terminal action is π's without noise (min_std = 0 there).
        let planner = planner(&f, lambda as f64, 0.0);
        let mut draws =
            RecordedDraws::from(f.pairs(&format!("{case}/value/lambda{lambda}/q_pairs")));
        let value = tch::no_grad(|| planner.estimate_value(&model, z, actions, &mut draws));
        assert!(draws.is_used_up(), "{case}: every recorded head pair is used");
        assert_close(
            &format!("{case} G, λ = {lambda}"),
            &value,
            f.get(&format!("{case}/value/lambda{lambda}")),
        );
    }
}

fn plan_iteration_matches(case: &str) {
    let f = fixture();
    let model = trained_model(&f, case);
    let p = |name: &str| f.get(&format!("{case}/plan/{name}"));
    let samples = p("noise").size()[1];
    let actions =
        (p("mean_in").unsqueeze(1) + p("std_in").unsqueeze(1) * p("noise")).clamp(-1.0, 1.0);
    assert_close(&format!("{case} plan actions"), &actions, p("actions"));
    let value_planner = planner(&f, 1.0, 0.0);
    let mut draws = RecordedDraws::from(f.pairs(&format!("{case}/plan/q_pairs")));
    let z = p("z").repeat([samples, 1]);
    let value = tch::no_grad(|| value_planner.estimate_value(&model, &z, &actions, &mut draws))
        .nan_to_num(0.0, None, None);
    assert_close(&format!("{case} plan value"), &value, p("value"));
    // The refit clamps the std at the std schedule's value (min_std = 0.05).
    let refit = planner(&f, 1.0, f.config["min_std"].as_f64().unwrap()).refit(
        &actions,
        &value,
        p("mean_in"),
    );
    assert_eq!(
        Vec::<i64>::try_from(&refit.elite_index).unwrap(),
        Vec::<i64>::try_from(p("elite_idxs")).unwrap(),
        "{case}: the same elites"
    );
    assert_close(&format!("{case} plan score"), &refit.score, p("score"));
    assert_close(&format!("{case} plan mean"), &refit.mean, p("mean"));
    assert_close(&format!("{case} plan std"), &refit.std, p("std"));
}

/// One of the fixture's `plan()` calls: its name, whether it starts an episode, the step and
/// whether it explores.
struct PlanCall {
    name: String,
    t0: bool,
    step: usize,
    explore: bool,
}

/// What the fixture's whole plans of `case` share: the config (parity.json's `plan_config` on
/// top), the first observation of the batch and the calls in order.
fn plan_setup(f: &Fixture, case: &str) -> (Config, ObsBatch, Vec<PlanCall>) {
    let plan_config = f.meta["plan_config"].as_object().expect("parity.json's plan_config");
    let sets: Vec<String> = plan_config.iter().map(|(k, v)| format!("{k}={v}")).collect();
    let first = |t: &Tensor| t.narrow(0, 0, 1);
    let obs = batch(f, case).obs.swap_remove(0);
    let obs = ObsBatch { state: obs.state.as_ref().map(first), rgb: obs.rgb.as_ref().map(first) };
    let calls = f.meta["plans"].as_object().expect("parity.json's plans");
    let calls = calls
        .iter()
        .map(|(name, call)| PlanCall {
            name: name.clone(),
            t0: call["t0"].as_bool().unwrap(),
            step: call["step"].as_u64().unwrap() as usize,
            explore: !call["eval_mode"].as_bool().unwrap(),
        })
        .collect();
    (f.agent_config_with(&sets), obs, calls)
}

/// Every draw the reference made in the plan call `at`.
fn recorded_plan_draws(f: &Fixture, at: &str) -> RecordedDraws {
    let mut normals: Vec<(&String, &Tensor)> =
        f.tensors.iter().filter(|(k, _)| k.starts_with(&format!("{at}/normal"))).collect();
    normals.sort_by_key(|(k, _)| k.as_str());
    let choices = Vec::<i64>::try_from(f.get(&format!("{at}/choice"))).unwrap();
    RecordedDraws {
        pairs: f.pairs(&format!("{at}/q_pairs")),
        normals: normals.into_iter().map(|(_, t)| t.shallow_clone()).collect(),
        choices: choices.into_iter().map(|c| c as usize).collect(),
    }
}

/// The reference's own `TDMPC.plan()`, three calls in a row, replayed through our production
/// planner (`Planner::plan`: the policy rollout, 6 CEM iterations with π's share of the
/// population, fused steps, refits with momentum, the warm start from the previous mean, the final
/// elite draw and the exploration noise) with every draw the reference made.
fn whole_plans_match(case: &str) {
    let f = fixture();
    let model = trained_model(&f, case);
    let (config, obs, calls) = plan_setup(&f, case);
    let mut planner = Planner::new(&config, config.uncertainty_cost);
    assert_close(
        &format!("{case} plans: z"),
        &model.encode(&obs),
        f.get(&format!("{case}/plans/z")),
    );
    for call in calls {
        let at = format!("{case}/plans/{}", call.name);
        if call.t0 {
            planner.reset();
        }
        planner.at_step(call.step);
        let mut draws = recorded_plan_draws(&f, &at);
        let action = planner.plan(&model, &obs, call.explore, &mut draws);
        assert!(draws.is_used_up(), "{at}: every recorded draw is used, and no other");
        assert_close(
            &format!("{at} action"),
            &Tensor::from_slice(&action),
            f.get(&format!("{at}/action")),
        );
        let mean = planner.previous_mean().expect("a plan keeps its mean");
        assert_close(&format!("{at} mean"), mean, f.get(&format!("{at}/mean")));
    }
}

#[test]
fn whole_plans_match_the_original() {
    whole_plans_match("all");
    whole_plans_match("state");
    report("whole plans");
}

/// The reference's `ReplayBuffer` (priorities written, a new episode at the max priority, PER
/// probabilities and importance weights, the sampled windows) and `RandomShiftsAug` (with its
/// recorded shifts), against ours (`ReplayBuffer::push`, `update_priorities`, `probabilities`,
/// `gather`; `shift_images` on bytes, as training shifts them, and on floats).
#[test]
fn replay_and_augmentation_match_the_original() {
    let f = fixture();
    let r = &f.meta["replay"];
    let n = |key: &str| r[key].as_u64().unwrap() as usize;
    let (steps, horizon) = (n("episode_length"), n("horizon"));
    let layout = Layout { state_dim: n("state_dim"), rgb_shape: None, action_dim: n("action_dim") };
    let mut buffer = ReplayBuffer::new(layout, horizon, 0.6, Some(n("capacity")));
    let floats = |name: &str| Vec::<f32>::try_from(f.get(name).reshape([-1])).unwrap();
    let episode = |k: usize| {
        let at = format!("replay/episode{k}");
        let (state, actions) = (floats(&format!("{at}/obs")), floats(&format!("{at}/action")));
        StoredEpisode::new(
            state,
            Vec::new(),
            actions,
            floats(&format!("{at}/reward")),
            vec![0.0; steps],
        )
    };
    let id = |window: i64| SampleId {
        episode: window as u64 / steps as u64,
        start: window as usize % steps,
    };
    buffer.push(episode(0)).unwrap();
    buffer.push(episode(1)).unwrap();
    let written = Vec::<i64>::try_from(f.get("replay/update/idxs")).unwrap();
    let priorities: Vec<f64> =
        floats("replay/update/priorities").iter().map(|&p| p as f64).collect();
    buffer.update_priorities(&written.iter().map(|&w| id(w)).collect::<Vec<_>>(), &priorities);
    buffer.push(episode(2)).unwrap();
    assert_eq!(f.get("replay/full").int64_value(&[]), 1, "the reference's ring is full");
    assert_eq!(
        f.get("replay/sample/replace").int64_value(&[]),
        0,
        "and samples without replacement"
    );
    assert!(buffer.is_full(), "ours is full too");
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    for _ in 0..50 {
        let mut ids = buffer.sample(n("batch"), 0.4, &mut rng).unwrap().ids;
        ids.sort_by_key(|id| (id.episode, id.start));
        ids.dedup();
        assert_eq!(ids.len(), n("batch"), "a full buffer's batch holds distinct windows");
    }
    let ours = Tensor::from_slice(&buffer.probabilities()).to_kind(Kind::Float);
    assert_close(
        "replay P ∝ p^α (the new episode at the max priority)",
        &ours,
        f.get("replay/sample/p"),
    );
    let sampled = Vec::<i64>::try_from(f.get("replay/sample/idxs")).unwrap();
    let windows: Vec<usize> = sampled.iter().map(|&w| w as usize).collect();
    let sample = buffer.gather(&windows, 0.4).unwrap();
    assert_close(
        "replay weights",
        &Tensor::from_slice(&sample.weights),
        f.get("replay/sample/weights"),
    );
    // The windows' actions at every step (past an episode's end both read on into what is
    // stored next: π's loss sees them), the rest up to each one's first done step (the losses
    // that read rewards and later observations mask what follows).
    let (their_done, their_action) = (f.get("replay/sample/done"), f.get("replay/sample/action"));
    let (their_reward, their_next) =
        (f.get("replay/sample/reward"), f.get("replay/sample/next_obs"));
    for (b, &window) in windows.iter().enumerate() {
        let b64 = b as i64;
        assert_close(
            "replay obs",
            &Tensor::from_slice(&sample.state[0][b * 2..b * 2 + 2]),
            &f.get("replay/sample/obs").get(b64),
        );
        for t in 0..horizon {
            assert_close(
                &format!("replay window {window}, step {t} action"),
                &Tensor::from_slice(&sample.actions[t][b..b + 1]),
                &their_action.get(t as i64).get(b64),
            );
        }
        for t in 0..horizon {
            let what = format!("replay window {window}, step {t}");
            assert_close(
                &format!("{what} reward"),
                &Tensor::from_slice(&sample.rewards[t][b..b + 1]),
                &their_reward.get(t as i64).get(b64),
            );
            assert_close(
                &format!("{what} next obs"),
                &Tensor::from_slice(&sample.state[t + 1][b * 2..b * 2 + 2]),
                &their_next.get(t as i64).get(b64),
            );
            assert_eq!(
                sample.done[t][b],
                their_done.double_value(&[t as i64, b64]) as f32,
                "{what} done"
            );
            if sample.done[t][b] == 1.0 {
                break;
            }
        }
    }
    // Shifts: theirs (x, y) in 0..=2 pad through grid_sample; ours (row, column) in −pad..=pad.
    let pad = f.get("aug/pad").int64_value(&[]);
    let drawn = Vec::<i64>::try_from(f.get("aug/shift").reshape([-1])).unwrap();
    let shifts: Vec<(i64, i64)> = drawn.chunks(2).map(|xy| (xy[1] - pad, xy[0] - pad)).collect();
    let (images, theirs) = (f.get("aug/images"), f.get("aug/shifted"));
    let bytes = shift_images(images, pad, &shifts);
    assert_eq!(bytes.kind(), Kind::Uint8);
    assert!(
        bytes.to_kind(Kind::Float).equal(&theirs.round()),
        "shifted bytes: the reference's pixels"
    );
    let floats = shift_images(&images.to_kind(Kind::Float), pad, &shifts);
    let worst = (floats - theirs).abs().max().double_value(&[]);
    // grid_sample interpolates at (almost exactly) pixel centres: within TOLERANCE of 255.
    assert!(
        worst <= 255.0 * TOLERANCE,
        "shifted floats differ by {worst} (grid_sample's rounding)"
    );
    report("replay and augmentation");
}

#[test]
fn updates_match_the_original_with_rgb_and_state() {
    updates_match("all");
    report("updates, rgb + state");
}

#[test]
fn updates_match_the_original_with_state_only() {
    updates_match("state");
    report("updates, state");
}

#[test]
fn value_estimates_match_the_original() {
    values_match("all");
    values_match("state");
    report("value estimates");
}

#[test]
fn a_planner_iteration_matches_the_original() {
    plan_iteration_matches("all");
    plan_iteration_matches("state");
    report("planner iteration");
}

/// The trained case's config: parity.json's `trained.config`, as its updates were recorded.
fn trained_config(f: &Fixture) -> Config {
    config_from(&f.meta["trained"]["config"], &[])
}

/// A figure of the trained case's config.
fn trained_usize(f: &Fixture, key: &str) -> usize {
    f.meta["trained"]["config"][key].as_u64().unwrap_or_else(|| panic!("trained.config.{key}"))
        as usize
}

/// The episodes stored under `trained/{which}/` (rows of every episode concatenated), as ours.
fn trained_episodes(f: &Fixture, which: &str) -> Vec<StoredEpisode> {
    let at = format!("trained/{which}");
    let floats =
        |name: &str| Vec::<f32>::try_from(f.get(&format!("{at}/{name}")).reshape([-1])).unwrap();
    let (obs, actions) = (floats("obs"), floats("action"));
    let (rewards, terminated) = (floats("reward"), floats("terminated"));
    let (s, a) = (trained_usize(f, "state_dim"), trained_usize(f, "action_dim"));
    let (mut row, mut step) = (0, 0);
    let lengths = Vec::<i64>::try_from(f.get(&format!("{at}/lengths"))).unwrap();
    lengths
        .iter()
        .map(|&len| {
            let len = len as usize;
            let episode = StoredEpisode::new(
                obs[row * s..(row + len + 1) * s].to_vec(),
                Vec::new(),
                actions[step * a..(step + len) * a].to_vec(),
                rewards[step..step + len].to_vec(),
                terminated[step..step + len].to_vec(),
            );
            (row, step) = (row + len + 1, step + len);
            episode
        })
        .collect()
}

/// A learner where the reference's pretraining left it: model, target, both optimisers' Adam
/// moments and step count, the update count.
fn trained_learner(f: &Fixture) -> Learner {
    let config = trained_config(f);
    let spec = ObsSpec { state_dim: Some(trained_usize(f, "state_dim") as i64), rgb_shape: None };
    let action_dim = trained_usize(f, "action_dim") as i64;
    let new = || Told::new(&spec, action_dim, &config, Device::Cpu).unwrap();
    let mut model = new();
    load(&mut model, f, "trained/start/model/");
    let mut learner = Learner::new(Method::Fowm, config.clone(), model, new(), 0);
    load(&mut learner.target, f, "trained/start/target/");
    // The original's moments per parameter, put in our layout through a scratch model.
    let steps = f.meta["trained"]["train_updates"].as_i64().unwrap();
    let mut moments = HashMap::new();
    for moment in ["m", "v"] {
        let mut scratch = new();
        load(&mut scratch, f, &format!("trained/start/adam/{moment}/"));
        for (name, value) in scratch.vs.variables() {
            let optimiser = if name.starts_with("pi.") { "pi" } else { "model" };
            moments.insert(format!("{optimiser}.{moment}.{name}"), value);
        }
    }
    for optimiser in ["model", "pi"] {
        moments.insert(format!("{optimiser}.steps"), Tensor::from_slice(&[steps]));
    }
    learner.model_optim.load_state("model", &moments).unwrap();
    learner.pi_optim.load_state("pi", &moments).unwrap();
    learner.updates = steps as usize;
    learner
}

/// The windows' probabilities p^α / Σ p^α of the reference's priorities `name`.
fn their_probabilities(f: &Fixture, name: &str, alpha: f64) -> Tensor {
    let p = f.get(name).to_kind(Kind::Double).pow_tensor_scalar(alpha);
    &p / p.sum(Kind::Double)
}

/// The trained case from where the reference's pretraining left it: its two buffers (the
/// offline one with the reference's priorities) and the learner ([`trained_learner`]).
struct TrainedRun {
    buffers: Buffers,
    learner: Learner,
    layout: Layout,
    beta: f64,
}

impl TrainedRun {
    fn new(f: &Fixture) -> Self {
        let config = trained_config(f);
        let alpha = config.per_alpha;
        let layout = Layout {
            state_dim: trained_usize(f, "state_dim"),
            rgb_shape: None,
            action_dim: trained_usize(f, "action_dim"),
        };
        let mut offline = ReplayBuffer::new(layout, config.horizon, alpha, None);
        for episode in trained_episodes(f, "offline") {
            offline.push(episode).unwrap();
        }
        let capacity = trained_usize(f, "max_buffer_size");
        let mut buffers =
            Buffers::new(Some(offline), layout, config.horizon, alpha, capacity, true);
        for episode in trained_episodes(f, "online") {
            buffers.push_online(episode).unwrap();
        }
        let offline = buffers.offline.as_mut().unwrap();
        assert!(offline.is_full(), "the offline buffer is full, as the reference's");
        let every: Vec<usize> = (0..offline.windows()).collect();
        let ids = offline.gather(&every, config.per_beta).unwrap().ids;
        let start = Vec::<f32>::try_from(f.get("trained/start/offline_priorities")).unwrap();
        // update_priorities adds the original's 10⁻⁶, which the stored priorities hold already.
        let start: Vec<f64> = start.iter().map(|&p| p as f64 - 1e-6).collect();
        offline.update_priorities(&ids, &start);
        Self { buffers, learner: trained_learner(f), layout, beta: config.per_beta }
    }

    /// One update on the batch the reference drew in its update `u` (each buffer's windows by
    /// its indices, with the Q-head pairs it drew), priorities written back; returns its figures
    /// and each part's importance weights (offline, online).
    fn update(&mut self, f: &Fixture, u: usize) -> (UpdateMetrics, [Vec<f32>; 2]) {
        let at = format!("trained/update{u}");
        let windows = |which: &str| -> Vec<usize> {
            let idxs = Vec::<i64>::try_from(f.get(&format!("{at}/{which}_idxs"))).unwrap();
            idxs.into_iter().map(|i| i as usize).collect()
        };
        let offline = self.buffers.offline.as_ref().unwrap();
        let offline = offline.gather(&windows("offline"), self.beta).unwrap();
        let online = self.buffers.online.gather(&windows("online"), self.beta).unwrap();
        let weights = [offline.weights.clone(), online.weights.clone()];
        let parts = vec![(offline, false), (online, true)];
        let batch = Batch::from_samples(parts, self.layout, Device::Cpu);
        let mut pairs = f.pairs(&format!("{at}/q_pairs"));
        let (metrics, priorities) = self.learner.update_with(&batch, &mut pairs);
        assert!(pairs.0.is_empty(), "{at}: every recorded head pair is used");
        self.buffers.update_priorities(&batch, &priorities);
        (metrics, weights)
    }
}

/// The reference pretrained (1000 updates of `TDMPC.update` on a 16-episode push dataset that
/// fowm-data collected), then three of its online updates with balanced batches: half from the
/// offline buffer (full: sampled without replacement), half from an online buffer of 4 other
/// episodes, each part's importance weights normalised on its own; the gradient clip fires in
/// update 3 and π's in all three, the AWR clamp on some samples (parity.json's `trained`).
/// Ours from the same start (weights, target, Adam moments, update count, offline priorities),
/// on the production paths: `Buffers::new` / `push_online`, `ReplayBuffer::gather` with the
/// reference's indices, `Batch::from_samples` (offline part first: theirs is online first),
/// `Learner::update_with` and `Buffers::update_priorities`.
#[test]
fn balanced_updates_of_a_trained_model_match_the_original() {
    let f = fixture();
    let mut run = TrainedRun::new(&f);
    let alpha = run.learner.config.per_alpha;
    for u in 1..=3 {
        let at = format!("trained/update{u}");
        let (metrics, weights) = run.update(&f, u);
        for (which, weights) in ["offline", "online"].iter().zip(&weights) {
            assert_close(
                &format!("{at} {which} weights"),
                &Tensor::from_slice(weights),
                f.get(&format!("{at}/{which}_weights")),
            );
        }
        assert_metrics_match(&f, &at, &metrics);
        let buffers = &run.buffers;
        for (which, buffer) in
            [("offline", buffers.offline.as_ref().unwrap()), ("online", &buffers.online)]
        {
            assert_close(
                &format!("{at} {which} probabilities"),
                &Tensor::from_slice(&buffer.probabilities()),
                &their_probabilities(&f, &format!("{at}/{which}_priorities"), alpha),
            );
        }
        if u == 1 || u == 3 {
            for (role, model) in [("model", &run.learner.model), ("target", &run.learner.target)] {
                let prefix = format!("trained/after{u}/{role}/");
                for (name, original) in originals(&f, &prefix) {
                    assert_close(&format!("{prefix}{name}"), &ours(model, name), original);
                }
            }
        }
    }
    report("balanced updates of a trained model");
}

/// ‖ours − original‖ over every parameter of `model` that the fixture holds under `prefix`.
fn distance(model: &Told, f: &Fixture, prefix: &str) -> f64 {
    originals(f, prefix)
        .into_iter()
        .map(|(name, original)| {
            let diff = ours(model, name).to_kind(Kind::Double)
                - original.to_kind(Kind::Double).reshape(ours(model, name).size());
            diff.square().sum(Kind::Double).double_value(&[])
        })
        .sum::<f64>()
        .sqrt()
}

/// bfloat16 held to float32's own noise. Updates: the trained case's three updates with bfloat16
/// autocast in model and target (as training runs them on CPUs with AMX-BF16; forced here, the
/// rounding is bfloat16's on any CPU) end this far from the reference's float32 weights, against
/// ours in float32 on the same batches in another order (3, 2, 1). Plans: the whole `plan()`
/// calls with the bfloat16 planning copy (`Told::copy_in`, as `Actor` plans) and the reference's
/// draws, against float32 with other draws (another seed).
///
/// Measured on 2026-12-24 (AMD EPYC, AVX2): updates 0.028 of the distance the float32 updates
/// moved against 0.33 for another batch order (ratio 0.085); plans 0.18 (rgb + state: one
/// elite chosen differently) and 0.0068 (state) against 1.5 and 1.1 with other draws. The
/// bounds below leave a factor of about 3 over the largest ratio.
#[test]
fn bfloat16_stays_within_float32s_own_noise() {
    let f = fixture();
    let start = distance(&trained_learner(&f).model, &f, "trained/after3/model/");
    let run = |order: [usize; 3], autocast: bool| {
        let mut run = TrainedRun::new(&f);
        run.learner.model.set_autocast(autocast);
        run.learner.target.set_autocast(autocast);
        for u in order {
            run.update(&f, u);
        }
        distance(&run.learner.model, &f, "trained/after3/model/")
    };
    let float32 = run([1, 2, 3], false);
    let bfloat16 = run([1, 2, 3], true);
    let other_order = run([3, 2, 1], false);
    eprintln!(
        "updates: ‖w − w_original‖ / ‖w_original − w_start‖: float32 {:.2e}, bfloat16 {:.2e}, \
         float32 in another batch order {:.2e}",
        float32 / start,
        bfloat16 / start,
        other_order / start
    );
    assert!(float32 / start < 1e-4, "float32 ends where the reference does");
    assert!(
        bfloat16 > 10.0 * float32,
        "autocast is on: bfloat16 rounds ({bfloat16:e} against {float32:e})"
    );
    assert!(
        bfloat16 <= BF16_UPDATE_SHARE * other_order,
        "bfloat16 updates drift {bfloat16:e} from the reference: more than {BF16_UPDATE_SHARE} \
         of another batch order's {other_order:e}"
    );

    // Plans: the mean distance of each call's action from the reference's.
    let plans = |case: &str, model: &Told, seed: Option<u64>| -> f64 {
        let (config, obs, calls) = plan_setup(&f, case);
        let mut planner = Planner::new(&config, config.uncertainty_cost);
        let mut total = 0.0;
        for (k, call) in calls.iter().enumerate() {
            let at = format!("{case}/plans/{}", call.name);
            if call.t0 {
                planner.reset();
            }
            planner.at_step(call.step);
            let action = match seed {
                None => planner.plan(model, &obs, call.explore, &mut recorded_plan_draws(&f, &at)),
                Some(seed) => {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed * 100 + k as u64);
                    planner.plan(model, &obs, call.explore, &mut rng)
                }
            };
            let theirs = f.get(&format!("{at}/action")).to_kind(Kind::Float);
            total += (Tensor::from_slice(&action) - theirs).norm().double_value(&[]);
        }
        total / calls.len() as f64
    };
    for case in ["all", "state"] {
        let model = trained_model(&f, case);
        let copy = model.copy_in(Kind::BFloat16).unwrap();
        let bfloat16 = plans(case, &copy, None);
        let seeds: Vec<f64> = (1..=4).map(|seed| plans(case, &model, Some(seed))).collect();
        let other_seeds = seeds.iter().sum::<f64>() / seeds.len() as f64;
        eprintln!(
            "plans ({case}): ‖a − a_original‖: bfloat16 {bfloat16:.3e}, float32 with other \
             draws {other_seeds:.3e} ({seeds:.3?})"
        );
        assert!(
            bfloat16 <= BF16_PLAN_SHARE * other_seeds,
            "{case}: bfloat16 plans {bfloat16:e} from the reference's actions: more than \
             {BF16_PLAN_SHARE} of other draws' {other_seeds:e}"
        );
    }
}
