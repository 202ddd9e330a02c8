//! Every shipped xArm and D4RL preset against the authors' own configuration (`cfgs/config.yaml`,
//! overlaid with `cfgs/tasks/{task}.yaml`, and `cfgs/pixels.yaml` for the xArm image keys), read from
//! `../shared/reference/fowm` where it exists (the test says when it is skipped). Each key of
//! theirs is either compared with ours (under our name and units) or listed here with the reason it
//! has no counterpart, so a key they add or a value we change shows up.

use fowm_lab::config::Config;
use fowm_lab::Method;
use std::path::{Path, PathBuf};

/// The authors' source tree, if this checkout sits beside it.
fn reference() -> Option<PathBuf> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/reference/fowm/cfgs");
    path.is_dir().then_some(path)
}

/// The authors' keys that have no counterpart in a run's config, and why.
const UNMAPPED: &[(&str, &str)] = &[
    ("task", "the run's --task"),
    ("modality", "the run's --obs"),
    ("episode_length", "the env's own"),
    ("reward_scale", "1.0, read only for tasks other than xArm, D4RL locomotion and mazes"),
    ("mpc", "true: methods that plan, plan"),
    ("kappa", "read nowhere in the authors' code"),
    ("log_std_min", "read nowhere in the authors' code"),
    ("log_std_max", "read nowhere in the authors' code"),
    ("per", "true: replay is always prioritised"),
    ("utd", "1: one update per agent step"),
    ("dataset_dir", "the run's --dataset"),
    ("data_first_percent", "1.0: the whole dataset"),
    ("is_data_clip", "true: replay::DATA_CLIP"),
    ("data_clip_eps", "1e-5: replay::DATA_CLIP = 1 - 1e-5"),
    ("pretrained_model_path", "the run's --resume"),
    ("modem", "false: MoDem is not this method"),
    ("use_wandb", "logging"),
    ("wandb_project", "logging"),
    ("wandb_entity", "logging"),
    ("device", "the run's --device"),
    ("buffer_device", "the run's --device"),
    ("seed", "the run's --seed"),
    ("exp_name", "the run's --out"),
    ("notes", "logging"),
    ("save_freq", "checkpoints: save_freq counts agent steps, 0 at the end only"),
    ("save_video", "the run's --video-every"),
    ("save_model", "the run's checkpoint is always kept"),
    ("save_buffer", "the run's --keep-episodes"),
    ("frame_stack", "an env option (frame_stack), 1 in the paper's xArm runs"),
];

fn load(path: &Path) -> serde_yaml::Mapping {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_yaml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn number(value: &serde_yaml::Value) -> Option<f64> {
    match value {
        serde_yaml::Value::Number(n) => n.as_f64(),
        // YAML 1.1 floats such as `3e-4` read as strings.
        serde_yaml::Value::String(s) => s.parse().ok(),
        serde_yaml::Value::Bool(b) => Some(f64::from(u8::from(*b))),
        _ => None,
    }
}

#[test]
fn the_xarm_and_d4rl_presets_hold_the_authors_values() {
    let Some(cfgs) = reference() else {
        eprintln!(
            "skipped: ../shared/reference/fowm (the authors' code) is not beside this checkout"
        );
        return;
    };
    let presets = [("xarm/push", "xarm_push", true), ("xarm/lift", "xarm_lift", true)];
    let d4rl = [("d4rl/hopper", "hopper", false), ("d4rl/antmaze-medium", "antmaze", false)];
    for (ours, theirs, pixels) in presets.into_iter().chain(d4rl) {
        let mut authors = load(&cfgs.join("config.yaml"));
        let mut overlays = vec![cfgs.join(format!("tasks/{theirs}.yaml"))];
        overlays.extend(pixels.then(|| cfgs.join("pixels.yaml")));
        for overlay in overlays {
            for (k, v) in load(&overlay) {
                authors.insert(k, v);
            }
        }
        let config = Config::resolve(ours, Method::Fowm, None, &[]).unwrap();
        let table = toml::Table::try_from(&config).unwrap();
        let get = |key: &str| {
            let value = table.get(key).unwrap_or_else(|| panic!("we have no config key {key}"));
            value
                .as_float()
                .or(value.as_integer().map(|i| i as f64))
                .or(value.as_bool().map(f64::from))
        };
        let (mut mismatches, mut compared) = (Vec::new(), 0);
        for (key, value) in &authors {
            let key = key.as_str().expect("string keys");
            if UNMAPPED.iter().any(|(k, _)| *k == key) {
                continue;
            }
            // (our value, their value) under our names and units.
            let (mine, theirs): (Option<f64>, Option<f64>) = match key {
                "train_steps" => (
                    Some(get("offline_steps").unwrap() + get("train_steps").unwrap()),
                    number(value),
                ),
                // Theirs counts env steps, ours agent steps.
                "eval_freq" => {
                    (Some(get("eval_freq").unwrap() * get("action_repeat").unwrap()), number(value))
                }
                "max_buffer_size" => (get("buffer_size"), number(value)),
                "demo_schedule" => (get("offline_ratio"), number(value)),
                // `${min_std}` and `${horizon}`: constant, which ours writes as no schedule.
                "std_schedule" | "horizon_schedule" => {
                    let text = table[key].as_str().unwrap().to_owned();
                    assert!(
                        value.as_str().is_some_and(|v| v.starts_with("${")),
                        "{theirs}: {key} = {value:?}"
                    );
                    (Some(f64::from(u8::from(text.is_empty()))), Some(1.0))
                }
                "offline_steps" if value.as_str() == Some("${train_steps}/2") => continue,
                _ => (get(key), number(value)),
            };
            compared += 1;
            if mine.is_none() || theirs.is_none() || (mine.unwrap() - theirs.unwrap()).abs() > 1e-12
            {
                mismatches.push(format!("{key}: ours {mine:?}, theirs {value:?}"));
            }
        }
        // The image pad, which theirs computes from the image size.
        if pixels {
            let image = number(&authors["img_size"]).unwrap();
            if get("shift_pad") != Some((image / 21.0).floor()) {
                mismatches.push(format!(
                    "shift_pad: ours {:?}, theirs int({image} / 21)",
                    get("shift_pad")
                ));
            }
        }
        // Their reward normaliser is chosen by the task's name (helper.py's
        // get_reward_normalizer): the locomotion tasks' returns are scaled to span 1000, the
        // mazes' rewards shifted by −1.
        let (range, shift) = match theirs {
            "hopper" => (1000.0, 0.0),
            "antmaze" => (0.0, -1.0),
            _ => (0.0, 0.0),
        };
        for (key, value) in [("reward_return_range", range), ("reward_shift", shift)] {
            if get(key) != Some(value) {
                mismatches.push(format!("{key}: ours {:?}, theirs {value}", get(key)));
            }
        }
        assert!(mismatches.is_empty(), "{ours} against {theirs}.yaml:\n{}", mismatches.join("\n"));
        let least = if pixels { 35 } else { 30 };
        assert!(compared >= least, "{ours}: only {compared} of the authors' keys compared");
        eprintln!("{ours}: {compared} keys of {theirs}.yaml hold the authors' values");
    }
}
