//! Where the planner's world model is wrong: from evaluation start states, the model's H-step
//! reward sum and penalised value for π's own action sequence and for the best of N uniform
//! random sequences (best by the model's value), each against the env's reward sum for the same
//! actions from the same start (docs/results/near-expert/).
//!
//!     cargo run --release --example plan_probe -- RUN/checkpoint.safetensors [EPISODES] [N]
//!
//! The env is made in-process as the run made it (task, observations, action repeat).

use fowm_agent::model::{ObsBatch, Told};
use fowm_agent::planner::Planner;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: plan_probe CHECKPOINT [EPISODES (4)] [RANDOM SEQUENCES (2000)]";
    let checkpoint = args.first().ok_or_else(|| anyhow::anyhow!(usage))?;
    let number = |i: usize, default: i64| -> anyhow::Result<i64> {
        args.get(i).map_or(Ok(default), |a| a.parse().map_err(|_| anyhow::anyhow!(usage)))
    };
    let (episodes, n) = (number(1, 4)?, number(2, 2000)?);
    let (info, config, learner) = fowm_agent::load_agent(checkpoint.as_ref(), Device::Cpu)?;
    let model: &Told = &learner.model;
    let penalised = Planner::new(&config, info.method.uncertainty_cost(&config));
    let free = Planner::new(&config, 0.0);
    let h = config.horizon as i64;
    let mut env = fowm_envs::make_with(&info.task, &info.env_options(&config))?;
    let rng = ChaCha8Rng::seed_from_u64(0);
    tch::manual_seed(0);
    println!(
        "λ = {}; the model's Σr, value and penalty against the env's Σr over {h} steps",
        penalised.uncertainty_cost
    );
    for episode in 0..episodes as u64 {
        let seed = 1_000_000 + episode;
        let obs = env.reset(Some(seed))?.obs;
        let state = obs
            .get("state")
            .ok_or_else(|| anyhow::anyhow!("the probe needs state observations"))?;
        let batch = ObsBatch {
            state: Some(Tensor::from_slice(&state.to_f32_vec()).unsqueeze(0)),
            rgb: None,
        };
        let (values, penalties, rewards, sequences) = tch::no_grad(|| {
            let z0 = model.encode(&batch);
            let mut z = z0.shallow_clone();
            let pi: Vec<Tensor> = (0..h)
                .map(|_| {
                    let a = model.pi(&z);
                    z = model.next(&z, &a).0;
                    a
                })
                .collect();
            let pi = Tensor::stack(&pi, 0);
            let random = Tensor::rand([h, n, pi.size()[2]], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
            // Row n is π's sequence.
            let sequences = Tensor::cat(&[random, pi], 1);
            let z = z0.repeat([n + 1, 1]);
            let mut pairs = rng.clone();
            let value = penalised.estimate_value(model, &z, &sequences, &mut pairs);
            let mut pairs = rng.clone();
            let unpenalised = free.estimate_value(model, &z, &sequences, &mut pairs);
            let mut rewards = Tensor::zeros([n + 1, 1], (Kind::Float, Device::Cpu));
            let mut latent = z.shallow_clone();
            for t in 0..h {
                let (next, reward) = model.next(&latent, &sequences.get(t));
                rewards += reward;
                latent = next;
            }
            let penalty = &unpenalised - &value;
            (value, penalty, rewards, sequences)
        });
        let best = values.squeeze_dim(1).narrow(0, 0, n).argmax(0, false).int64_value(&[]);
        for (label, row) in [("π", n), ("best random", best)] {
            let actions: Vec<Vec<f32>> = (0..h)
                .map(|t| Vec::<f32>::try_from(sequences.get(t).get(row)))
                .collect::<Result<_, _>>()?;
            env.reset(Some(seed))?;
            let mut truth = 0.0;
            for a in &actions {
                truth += env.step(a)?.reward;
            }
            println!(
                "seed {seed} {label:>11}: model Σr {:7.3}, env Σr {truth:7.3}; value {:7.3}, penalty {:.4}; first action {:?}",
                rewards.double_value(&[row, 0]),
                values.double_value(&[row, 0]),
                penalties.double_value(&[row, 0]),
                actions[0]
            );
        }
    }
    Ok(())
}
