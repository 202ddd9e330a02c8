//! D4RL's normalised score: `100 × (return − random) / (expert − random)`, with the reference
//! returns D4RL publishes for each task family (its `infos.REF_MIN_SCORE` and `REF_MAX_SCORE`).

/// The returns of a random and of an expert policy that a task's scores are measured between.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReferenceReturns {
    pub random: f64,
    pub expert: f64,
}

/// D4RL's reference returns of `task` (a fowm task id such as `d4rl/hopper`, or a D4RL dataset
/// name such as `hopper-medium-replay-v2`); `None` for a task D4RL does not score.
pub fn reference_returns(task: &str) -> Option<ReferenceReturns> {
    let family = task.strip_prefix("d4rl/").unwrap_or(task);
    let family = family.split(['-', '_']).next().unwrap_or(family);
    match family {
        "hopper" => Some(ReferenceReturns { random: -20.272305, expert: 3234.3 }),
        "antmaze" => Some(ReferenceReturns { random: 0.0, expert: 1.0 }),
        _ => None,
    }
}

/// The normalised score (in percent) of an episode return on `task`; `None` where D4RL does not
/// score the task.
pub fn normalized_score(task: &str, episode_return: f64) -> Option<f64> {
    let reference = reference_returns(task)?;
    Some(100.0 * (episode_return - reference.random) / (reference.expert - reference.random))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_run_from_random_to_expert() {
        assert_eq!(normalized_score("d4rl/hopper", -20.272305), Some(0.0));
        assert!((normalized_score("d4rl/hopper", 3234.3).unwrap() - 100.0).abs() < 1e-9);
        // D4RL's hopper-medium-v2 behaviour policy returns about 1422: a score of about 44.3.
        let medium = normalized_score("hopper-medium-v2", 1422.06).unwrap();
        assert!((medium - 44.32).abs() < 0.01, "{medium}");
        assert_eq!(normalized_score("d4rl/antmaze-medium", 0.7), Some(70.0));
        assert_eq!(normalized_score("xarm/push", 10.0), None);
    }
}
