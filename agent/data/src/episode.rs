//! One episode as it is recorded: T+1 observations per key, and T actions, rewards and flags.

use crate::format::FieldSpec;
use anyhow::Context;
use fowm_proto::{ArrayData, DType, InfoValue, Observation, StepOutcome};
use std::collections::BTreeMap;

/// The rows of one observation key, in its dtype.
#[derive(Clone, Debug, PartialEq)]
pub enum Column {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

impl Column {
    fn push(&mut self, data: &ArrayData) -> anyhow::Result<()> {
        match (self, data) {
            (Column::F32(rows), ArrayData::Float32(v)) => rows.extend_from_slice(v),
            (Column::U8(rows), ArrayData::Uint8(v)) => rows.extend_from_slice(v),
            (Column::F32(rows), ArrayData::Float64(v)) => rows.extend(v.iter().map(|&x| x as f32)),
            (_, other) => {
                anyhow::bail!("observation dtype changed to {} within an episode", other.dtype())
            }
        }
        Ok(())
    }

    /// Little-endian bytes of the rows.
    pub fn to_le_bytes(&self) -> Vec<u8> {
        match self {
            Column::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Column::U8(v) => v.clone(),
        }
    }

    pub fn byte_len(&self) -> usize {
        match self {
            Column::F32(v) => 4 * v.len(),
            Column::U8(v) => v.len(),
        }
    }
}

/// A finished or running episode. Observation row `t` is what the agent saw before action `t`; the
/// last row is the observation after the last step.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub observations: BTreeMap<String, Column>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<u8>,
    pub truncated: Vec<u8>,
    /// `info["is_success"]` after each step.
    pub success: Vec<u8>,
}

impl Episode {
    /// Starts an episode at its reset observation.
    pub fn start(first: &Observation) -> anyhow::Result<Self> {
        let mut observations = BTreeMap::new();
        for (key, array) in &first.0 {
            let mut column = match array.dtype() {
                DType::Uint8 => Column::U8(Vec::new()),
                DType::Float32 | DType::Float64 => Column::F32(Vec::new()),
            };
            column.push(array.data())?;
            observations.insert(key.clone(), column);
        }
        Ok(Self {
            observations,
            actions: Vec::new(),
            rewards: Vec::new(),
            terminated: Vec::new(),
            truncated: Vec::new(),
            success: Vec::new(),
        })
    }

    /// Records one step: the action taken and what it led to.
    pub fn push(&mut self, action: &[f32], outcome: &StepOutcome) -> anyhow::Result<()> {
        anyhow::ensure!(
            outcome.obs.0.len() == self.observations.len(),
            "the observation keys changed within an episode"
        );
        for (key, column) in &mut self.observations {
            let array = outcome
                .obs
                .get(key)
                .with_context(|| format!("observation key {key:?} is missing"))?;
            column.push(array.data())?;
        }
        self.actions.extend_from_slice(action);
        self.rewards.push(outcome.reward as f32);
        self.terminated.push(outcome.terminated as u8);
        self.truncated.push(outcome.truncated as u8);
        self.success
            .push(matches!(outcome.info.get("is_success"), Some(InfoValue::Bool(true))) as u8);
        Ok(())
    }

    /// Steps taken.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Whether the last step terminated or truncated the episode.
    pub fn is_finished(&self) -> bool {
        self.terminated.last().zip(self.truncated.last()).is_some_and(|(a, b)| a + b > 0)
    }

    /// Whether the episode succeeded (success at its last step).
    pub fn succeeded(&self) -> bool {
        self.success.last() == Some(&1)
    }

    /// The sum of the rewards.
    pub fn episode_return(&self) -> f64 {
        self.rewards.iter().map(|&r| r as f64).sum()
    }

    /// Bytes this episode takes in a chunk.
    pub fn byte_len(&self) -> usize {
        self.observations.values().map(Column::byte_len).sum::<usize>()
            + 4 * self.actions.len()
            + 7 * self.len()
    }

    /// The per-row dtype and shape of each observation key, from `observation` (a reset's).
    pub fn field_specs(observation: &Observation) -> BTreeMap<String, FieldSpec> {
        observation
            .0
            .iter()
            .map(|(key, array)| {
                let dtype =
                    if array.dtype() == DType::Uint8 { DType::Uint8 } else { DType::Float32 };
                (key.clone(), FieldSpec { dtype, shape: array.shape().to_vec() })
            })
            .collect()
    }
}
