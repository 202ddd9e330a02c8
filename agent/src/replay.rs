//! Replay: episodes stored as they came (images as uint8), sampled as sequences of `horizon` steps
//! with prioritised replay (α, β), and balanced batches drawn from an offline and an online buffer.

use crate::model::ObsBatch;
use crate::rewards::RewardTransform;
use fowm_data::{Dataset, FieldSpec, ObsSlice};
use fowm_proto::DType;
use rand::Rng;
use std::collections::VecDeque;
use tch::{Device, Kind, Tensor};

/// One stored episode: `len + 1` observations, `len` actions and rewards, a priority per window.
pub struct StoredEpisode {
    pub state: Vec<f32>,
    pub rgb: Vec<u8>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    /// 1 where the step ended in a terminal state (no bootstrapping past it), else 0.
    pub terminated: Vec<f32>,
    /// Priority of the sequence starting at each step (only starts with a full horizon ahead).
    priorities: Vec<f64>,
}

impl StoredEpisode {
    pub fn new(
        state: Vec<f32>,
        rgb: Vec<u8>,
        actions: Vec<f32>,
        rewards: Vec<f32>,
        terminated: Vec<f32>,
    ) -> Self {
        Self { state, rgb, actions, rewards, terminated, priorities: Vec::new() }
    }

    /// A recorded episode as stored for replay (observation keys `state` and `rgb`).
    pub fn from_episode(episode: &fowm_data::Episode) -> Self {
        use fowm_data::Column;
        let state = match episode.observations.get("state") {
            Some(Column::F32(v)) => v.clone(),
            _ => Vec::new(),
        };
        let rgb = match episode.observations.get("rgb") {
            Some(Column::U8(v)) => v.clone(),
            _ => Vec::new(),
        };
        let terminated = episode.terminated.iter().map(|&t| t as f32).collect();
        Self::new(state, rgb, episode.actions.clone(), episode.rewards.clone(), terminated)
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// Per-row sizes of what a buffer stores.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Layout {
    pub state_dim: usize,
    pub rgb_shape: Option<[usize; 3]>,
    pub action_dim: usize,
}

impl Layout {
    /// The layout of a dataset's (or env's) observation fields and an action size.
    pub fn of_fields(
        fields: &std::collections::BTreeMap<String, FieldSpec>,
        action_dim: usize,
    ) -> Self {
        Self {
            state_dim: fields.get("state").map_or(0, FieldSpec::row_len),
            rgb_shape: fields.get("rgb").map(|f| [f.shape[0], f.shape[1], f.shape[2]]),
            action_dim,
        }
    }

    fn rgb_len(&self) -> usize {
        self.rgb_shape.map_or(0, |s| s.iter().product())
    }
}

/// Where a sampled sequence came from, for priority updates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SampleId {
    /// The episode's serial number in its buffer (stable while the episode is held).
    pub episode: u64,
    pub start: usize,
}

/// A buffer of episodes, optionally bounded in steps (oldest episodes leave first).
pub struct ReplayBuffer {
    pub layout: Layout,
    episodes: VecDeque<StoredEpisode>,
    /// Serial number of `episodes[0]`.
    first_serial: u64,
    capacity_steps: Option<usize>,
    steps: usize,
    horizon: usize,
    alpha: f64,
    /// Whether an episode has left for lack of room.
    evicted: bool,
}

/// Sequences sampled from a buffer.
pub struct Sample {
    /// Observations at t = 0..=horizon, each [B, ...].
    pub state: Vec<Vec<f32>>,
    pub rgb: Vec<Vec<u8>>,
    /// Actions and rewards at t = 0..horizon, flattened [B, ...].
    pub actions: Vec<Vec<f32>>,
    pub rewards: Vec<Vec<f32>>,
    pub terminated: Vec<Vec<f32>>,
    /// 1 where the step is its episode's last, or past it (the window runs over the end).
    pub done: Vec<Vec<f32>>,
    /// Importance weights (N P(i))^−β normalised by their maximum.
    pub weights: Vec<f32>,
    pub ids: Vec<SampleId>,
}

/// Dataset actions are clipped to ±(1 − 10⁻⁵) when loaded (the original's `is_data_clip`), so
/// that no action sits on the bounds of π's tanh.
pub const DATA_CLIP: f32 = 1.0 - 1e-5;

impl ReplayBuffer {
    pub fn new(layout: Layout, horizon: usize, alpha: f64, capacity_steps: Option<usize>) -> Self {
        Self {
            layout,
            episodes: VecDeque::new(),
            first_serial: 0,
            capacity_steps,
            steps: 0,
            horizon,
            alpha,
            evicted: false,
        }
    }

    /// A buffer holding every episode of `dataset`.
    pub fn from_dataset(
        dataset: &Dataset,
        layout: Layout,
        horizon: usize,
        alpha: f64,
    ) -> anyhow::Result<Self> {
        let mut buffer = Self::new(layout, horizon, alpha, None);
        for episode in dataset.episodes() {
            let state = match (layout.state_dim, episode.obs("state", DType::Float32)) {
                (0, _) => Vec::new(),
                (_, ObsSlice::F32(s)) => s.into_owned(),
                (_, ObsSlice::U8(_)) => anyhow::bail!("dataset observation state is not float32"),
            };
            let rgb = match (layout.rgb_shape, episode.obs("rgb", DType::Uint8)) {
                (None, _) => Vec::new(),
                (Some(_), ObsSlice::U8(r)) => r.to_vec(),
                (Some(_), ObsSlice::F32(_)) => {
                    anyhow::bail!("dataset observation rgb is not uint8")
                }
            };
            let terminated = episode.terminated().iter().map(|&t| t as f32).collect();
            buffer.push(StoredEpisode::new(
                state,
                rgb,
                episode.actions().iter().map(|a| a.clamp(-DATA_CLIP, DATA_CLIP)).collect(),
                episode.rewards().into_owned(),
                terminated,
            ))?;
        }
        Ok(buffer)
    }

    /// This buffer bounded at `capacity_steps` (oldest episodes leave first), or unbounded.
    pub fn with_capacity(mut self, capacity_steps: Option<usize>) -> Self {
        self.capacity_steps = capacity_steps;
        self
    }

    /// Whether the buffer is full, as the original's ring: its steps reach its capacity, or an
    /// episode has left for room. A full buffer is sampled without replacement.
    pub fn is_full(&self) -> bool {
        self.evicted || self.capacity_steps.is_some_and(|c| self.steps >= c)
    }

    /// Steps held.
    pub fn steps(&self) -> usize {
        self.steps
    }

    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Every state observation held (each episode's, its last included), as [N, state_dim]
    /// float32; `None` without state observations or episodes.
    pub fn states(&self) -> Option<tch::Tensor> {
        let dim = self.layout.state_dim;
        let rows: Vec<f32> = self.episodes.iter().flat_map(|e| e.state.iter().copied()).collect();
        (dim > 0 && !rows.is_empty())
            .then(|| tch::Tensor::from_slice(&rows).view([(rows.len() / dim) as i64, dim as i64]))
    }

    /// Sequences that can be sampled.
    pub fn windows(&self) -> usize {
        self.episodes.iter().map(|e| e.priorities.len()).sum()
    }

    /// Adds an episode (its windows at the highest priority seen so far).
    pub fn push(&mut self, mut episode: StoredEpisode) -> anyhow::Result<()> {
        let (l, t) = (self.layout, episode.len());
        anyhow::ensure!(
            episode.state.len() == (t + 1) * l.state_dim
                && episode.rgb.len() == (t + 1) * l.rgb_len()
                && episode.actions.len() == t * l.action_dim
                && episode.terminated.len() == t,
            "an episode's arrays do not match the buffer layout"
        );
        // Every step can start a window (the loss is masked after the episode ends); new windows
        // get the highest priority the buffer holds now, as the original's ReplayBuffer.add.
        let priorities = self.episodes.iter().flat_map(|e| e.priorities.iter().copied());
        let current_max = priorities.reduce(f64::max).unwrap_or(1.0);
        episode.priorities = vec![current_max; t];
        self.steps += t;
        self.episodes.push_back(episode);
        while let Some(capacity) = self.capacity_steps {
            if self.steps <= capacity || self.episodes.len() <= 1 {
                break;
            }
            let old = self.episodes.pop_front().expect("more than one episode");
            self.steps -= old.len();
            self.first_serial += 1;
            self.evicted = true;
        }
        Ok(())
    }

    /// Each window's priority^α, in window order (episode by episode, start by start).
    fn window_weights(&self) -> Vec<f64> {
        let priorities = self.episodes.iter().flat_map(|e| e.priorities.iter());
        priorities.map(|p| p.powf(self.alpha)).collect()
    }

    /// Each window's probability P ∝ priority^α, in window order (episode by episode, start by
    /// start).
    pub fn probabilities(&self) -> Vec<f64> {
        let weights = self.window_weights();
        let total: f64 = weights.iter().sum();
        weights.into_iter().map(|w| w / total).collect()
    }

    /// Samples `n` sequences with probability ∝ priority^α: with replacement, or, once the
    /// buffer is full and holds `n` windows, without (as the original's
    /// `np.random.choice(..., replace=not self._full)`).
    pub fn sample(&self, n: usize, beta: f64, rng: &mut impl Rng) -> anyhow::Result<Sample> {
        let mut weights = self.window_weights();
        anyhow::ensure!(
            !weights.is_empty(),
            "no episode of at least {} steps to sample from",
            self.horizon
        );
        let distinct = self.is_full() && n <= weights.len();
        let mut windows = Vec::with_capacity(n);
        // Rounds of draws from the windows not drawn yet (with replacement: one round), each
        // keeping the draws new to the batch, as numpy's choice without replacement.
        while windows.len() < n {
            let mut cumulative = Vec::with_capacity(weights.len());
            let mut total = 0.0;
            for w in &weights {
                total += w;
                cumulative.push(total);
            }
            anyhow::ensure!(
                total.is_finite() && total > 0.0,
                "the windows' priorities sum to {total}: nothing to sample by"
            );
            for _ in windows.len()..n {
                let u = rng.random::<f64>() * total;
                let window = cumulative.partition_point(|&c| c <= u).min(cumulative.len() - 1);
                let new = weights[window] > 0.0 && !windows.contains(&window);
                if !distinct || new {
                    windows.push(window);
                }
            }
            if distinct {
                windows.iter().for_each(|&w| weights[w] = 0.0);
            }
        }
        self.gather(&windows, beta)
    }

    /// The sequences of the given windows (indices in window order, as [`Self::probabilities`]),
    /// with their importance weights (N P(i))^−β normalised by their maximum.
    pub fn gather(&self, windows: &[usize], beta: f64) -> anyhow::Result<Sample> {
        let total: f64 = self.window_weights().iter().sum();
        let count = self.windows();
        anyhow::ensure!(count > 0, "no episode of at least {} steps to sample from", self.horizon);
        anyhow::ensure!(
            windows.iter().all(|&w| w < count),
            "a window index past the buffer's {count} windows"
        );
        let n = windows.len();
        let mut sample = Sample {
            state: vec![Vec::new(); self.horizon + 1],
            rgb: vec![Vec::new(); self.horizon + 1],
            actions: vec![Vec::new(); self.horizon],
            rewards: vec![Vec::new(); self.horizon],
            terminated: vec![Vec::new(); self.horizon],
            done: vec![Vec::new(); self.horizon],
            weights: Vec::with_capacity(n),
            ids: Vec::with_capacity(n),
        };
        let offsets: Vec<usize> = self
            .episodes
            .iter()
            .scan(0, |acc, e| {
                let start = *acc;
                *acc += e.priorities.len();
                Some(start)
            })
            .collect();
        let windows_count = count as f64;
        let (l, rgb_len) = (self.layout, self.layout.rgb_len());
        for &window in windows {
            let e = offsets.partition_point(|&o| o <= window) - 1;
            let start = window - offsets[e];
            let episode = &self.episodes[e];
            let probability = episode.priorities[start].powf(self.alpha) / total;
            sample.weights.push((windows_count * probability).powf(-beta) as f32);
            sample.ids.push(SampleId { episode: self.first_serial + e as u64, start });
            // Past the episode's end the window repeats its last observation, with zero rewards
            // and `done` set: the world model's and the values' losses mask those steps out. Its
            // actions read on into the episodes stored after it (zeros past the newest), as the
            // original's ring does: π's loss, unmasked there, regresses on them.
            let len = episode.len();
            for t in 0..=self.horizon {
                let row = (start + t).min(len);
                sample.state[t]
                    .extend_from_slice(&episode.state[row * l.state_dim..(row + 1) * l.state_dim]);
                sample.rgb[t].extend_from_slice(&episode.rgb[row * rgb_len..(row + 1) * rgb_len]);
                if t == self.horizon {
                    continue;
                }
                let step = start + t;
                if step < len {
                    sample.actions[t].extend_from_slice(
                        &episode.actions[step * l.action_dim..(step + 1) * l.action_dim],
                    );
                    sample.rewards[t].push(episode.rewards[step]);
                    sample.terminated[t].push(episode.terminated[step]);
                    sample.done[t].push((step + 1 == len) as u8 as f32);
                } else {
                    match self.read_on(e, step) {
                        Some((next, at)) => sample.actions[t].extend_from_slice(
                            &next.actions[at * l.action_dim..(at + 1) * l.action_dim],
                        ),
                        None => sample.actions[t].extend(std::iter::repeat_n(0.0, l.action_dim)),
                    }
                    sample.rewards[t].push(0.0);
                    sample.terminated[t].push(0.0);
                    sample.done[t].push(1.0);
                }
            }
        }
        let max = sample.weights.iter().copied().fold(f32::MIN_POSITIVE, f32::max);
        sample.weights.iter_mut().for_each(|w| *w /= max);
        Ok(sample)
    }

    /// The episode and step that `step` of episode `e` (at or past its end) reads on into: the
    /// episodes stored after it, in order; None past the newest.
    fn read_on(&self, mut e: usize, mut step: usize) -> Option<(&StoredEpisode, usize)> {
        while step >= self.episodes[e].len() {
            step -= self.episodes[e].len();
            e += 1;
            if e == self.episodes.len() {
                return None;
            }
        }
        Some((&self.episodes[e], step))
    }

    /// Sets the priorities of sampled sequences (episodes that have left are skipped).
    pub fn update_priorities(&mut self, ids: &[SampleId], priorities: &[f64]) {
        for (id, &p) in ids.iter().zip(priorities) {
            // As the original: the new priority plus 10⁻⁶, so no window becomes unsampleable.
            let p = p + 1e-6;
            if let Some(episode) = id
                .episode
                .checked_sub(self.first_serial)
                .and_then(|i| self.episodes.get_mut(i as usize))
            {
                if let Some(slot) = episode.priorities.get_mut(id.start) {
                    *slot = p;
                }
            }
        }
    }
}

/// A training batch on the device: observations at t = 0..=horizon, actions, rewards and terminal
/// flags [horizon, B, ·], importance weights [B, 1], and where each part came from.
pub struct Batch {
    pub obs: Vec<ObsBatch>,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub terminated: Tensor,
    /// 1 where a step ends its episode or lies past its end [horizon, B, 1].
    pub done: Tensor,
    pub weights: Tensor,
    /// (ids, from the online buffer?) per part, in batch order.
    pub parts: Vec<(Vec<SampleId>, bool)>,
}

impl Batch {
    /// The original's loss mask [horizon, B, 1]: 1 up to and including each window's first
    /// `done` step, 0 after it.
    pub fn loss_mask(&self) -> Tensor {
        let keep = (&self.done * -1.0 + 1.0).to_kind(Kind::Float);
        let horizon = keep.size()[0];
        let first = keep.narrow(0, 0, 1).ones_like();
        Tensor::cat(&[first, keep.narrow(0, 0, horizon - 1).cumprod(0, Kind::Float)], 0)
    }

    /// Stacks samples (offline part first) into tensors on `device`.
    pub fn from_samples(parts: Vec<(Sample, bool)>, layout: Layout, device: Device) -> Self {
        let horizon = parts[0].0.actions.len();
        let n: usize = parts.iter().map(|(s, _)| s.ids.len()).sum();
        let b = n as i64;
        let mut obs = Vec::with_capacity(horizon + 1);
        for t in 0..=horizon {
            let state = (layout.state_dim > 0).then(|| {
                let values: Vec<f32> =
                    parts.iter().flat_map(|(s, _)| s.state[t].iter().copied()).collect();
                Tensor::from_slice(&values).reshape([b, layout.state_dim as i64]).to_device(device)
            });
            let rgb = layout.rgb_shape.map(|[c, h, w]| {
                let values: Vec<u8> =
                    parts.iter().flat_map(|(s, _)| s.rgb[t].iter().copied()).collect();
                Tensor::from_slice(&values)
                    .reshape([b, c as i64, h as i64, w as i64])
                    .to_device(device)
            });
            obs.push(ObsBatch { state, rgb });
        }
        let stack = |f: fn(&Sample) -> &Vec<Vec<f32>>, width: i64| {
            let values: Vec<f32> = (0..horizon)
                .flat_map(|t| parts.iter().flat_map(move |(s, _)| f(s)[t].iter().copied()))
                .collect();
            Tensor::from_slice(&values).reshape([horizon as i64, b, width]).to_device(device)
        };
        let actions = stack(|s| &s.actions, layout.action_dim as i64);
        let rewards = stack(|s| &s.rewards, 1);
        let terminated = stack(|s| &s.terminated, 1);
        let done = stack(|s| &s.done, 1);
        let weights: Vec<f32> = parts.iter().flat_map(|(s, _)| s.weights.iter().copied()).collect();
        let weights = Tensor::from_slice(&weights).reshape([b, 1]).to_device(device);
        let parts = parts.into_iter().map(|(s, online)| (s.ids, online)).collect();
        Self { obs, actions, rewards, terminated, done, weights, parts }
    }
}

/// Draws a batch of `n`: `offline_ratio` of it from `offline`, the rest from `online` (all offline
/// while the online buffer has nothing to sample; all online without offline data).
pub fn sample_balanced(
    offline: Option<&ReplayBuffer>,
    online: Option<&ReplayBuffer>,
    n: usize,
    offline_ratio: f64,
    beta: f64,
    device: Device,
    rng: &mut impl Rng,
) -> anyhow::Result<Batch> {
    let online = online.filter(|b| b.windows() > 0);
    let offline = offline.filter(|b| b.windows() > 0);
    let from_offline = match (offline, online) {
        // int(ratio · n), as the original's demo_batch_size.
        (Some(_), Some(_)) => ((n as f64 * offline_ratio) as usize).min(n),
        (Some(_), None) => n,
        (None, Some(_)) => 0,
        (None, None) => anyhow::bail!("no data to sample a batch from"),
    };
    let mut parts = Vec::new();
    let layout = offline.or(online).expect("one buffer").layout;
    if from_offline > 0 {
        parts.push((offline.expect("offline data").sample(from_offline, beta, rng)?, false));
    }
    if from_offline < n {
        parts.push((online.expect("online data").sample(n - from_offline, beta, rng)?, true));
    }
    Ok(Batch::from_samples(parts, layout, device))
}

/// The offline buffer (the dataset, if the method uses one) and the online buffer (episodes
/// collected while finetuning), sampled together and re-prioritised together.
pub struct Buffers {
    pub offline: Option<ReplayBuffer>,
    pub online: ReplayBuffer,
    /// Whether online batches are balanced between the two ([`Buffers::sample`]); otherwise
    /// online episodes join the offline buffer, sampled alone (the original's
    /// `balanced_sampling: false`, TD-MPC (+offline)'s replay).
    pub balanced: bool,
    /// Applied to each episode's rewards as it is stored.
    rewards: RewardTransform,
}

impl Buffers {
    /// The buffers of a run: `offline` (the dataset's, if any) and an online buffer of
    /// `buffer_size` steps. The offline buffer is bounded at max(its steps, `buffer_size`), as
    /// the original's `ReplayBuffer(cfg, dataset)` (so a dataset of at least `buffer_size` steps
    /// fills it, and it is sampled without replacement); unbalanced, it takes the online
    /// episodes, oldest out first (the original overwrites its ring from the dataset's start).
    pub fn new(
        offline: Option<ReplayBuffer>,
        layout: Layout,
        horizon: usize,
        alpha: f64,
        buffer_size: usize,
        balanced: bool,
    ) -> Self {
        let offline = offline.map(|b| {
            let capacity = b.steps().max(buffer_size);
            b.with_capacity(Some(capacity))
        });
        let online = ReplayBuffer::new(layout, horizon, alpha, Some(buffer_size));
        Self { offline, online, balanced, rewards: RewardTransform::default() }
    }

    /// A run's buffers: `dataset`'s episodes (if any) offline and an empty online buffer, sized and
    /// sampled as `config` says, storing rewards as its normaliser says ([`RewardTransform`]).
    pub fn for_run(
        dataset: Option<&Dataset>,
        layout: Layout,
        config: &fowm_lab::Config,
    ) -> anyhow::Result<Self> {
        let (horizon, alpha) = (config.horizon, config.per_alpha);
        let offline =
            dataset.map(|d| ReplayBuffer::from_dataset(d, layout, horizon, alpha)).transpose()?;
        let rewards = RewardTransform::for_run(config, dataset)?;
        if !rewards.is_identity() {
            tracing::info!("rewards are stored as {:.6} r + {}", rewards.scale, rewards.shift);
        }
        let buffers = Self::new(
            offline,
            layout,
            horizon,
            alpha,
            config.buffer_size,
            config.balanced_sampling,
        );
        Ok(buffers.with_rewards(rewards))
    }

    /// These buffers storing rewards transformed by `rewards`: the offline data's now, each online
    /// episode's as it comes.
    pub fn with_rewards(mut self, rewards: RewardTransform) -> Self {
        if let Some(offline) = self.offline.as_mut() {
            offline.episodes.iter_mut().for_each(|e| rewards.apply(&mut e.rewards));
        }
        self.rewards = rewards;
        self
    }

    /// Adds an episode collected online: to the online buffer, or (unbalanced, with offline
    /// data) to the offline one.
    pub fn push_online(&mut self, mut episode: StoredEpisode) -> anyhow::Result<()> {
        self.rewards.apply(&mut episode.rewards);
        match (self.balanced, self.offline.as_mut()) {
            (false, Some(offline)) => offline.push(episode),
            _ => self.online.push(episode),
        }
    }

    /// Whether either buffer has a window to sample.
    pub fn has_data(&self) -> bool {
        self.offline.as_ref().is_some_and(|b| b.windows() > 0) || self.online.windows() > 0
    }

    /// A batch of `n`, `offline_ratio` of it offline ([`sample_balanced`]); `online: false`
    /// samples the offline buffer alone, and so does an unbalanced one (which holds both).
    pub fn sample(
        &self,
        n: usize,
        offline_ratio: f64,
        online: bool,
        beta: f64,
        device: Device,
        rng: &mut impl Rng,
    ) -> anyhow::Result<Batch> {
        let online = (online && (self.balanced || self.offline.is_none())).then_some(&self.online);
        sample_balanced(self.offline.as_ref(), online, n, offline_ratio, beta, device, rng)
    }

    /// Gives each sample of `batch` its new priority, in the buffer it came from.
    pub fn update_priorities(&mut self, batch: &Batch, priorities: &[f64]) {
        let mut start = 0;
        for (ids, from_online) in &batch.parts {
            let part = &priorities[start..start + ids.len()];
            start += ids.len();
            match (from_online, self.offline.as_mut()) {
                (true, _) => self.online.update_priorities(ids, part),
                (false, Some(buffer)) => buffer.update_priorities(ids, part),
                (false, None) => {}
            }
        }
    }
}

/// Random-shift augmentation: pads each image by `pad` (edge pixels repeated) and crops it back at
/// a random integer offset per image (drawn per image: the row offset, then the column offset).
pub fn random_shift(images: &Tensor, pad: i64, rng: &mut impl Rng) -> Tensor {
    if pad == 0 || images.numel() == 0 {
        return images.shallow_clone();
    }
    let shifts: Vec<(i64, i64)> = (0..images.size()[0])
        .map(|_| (rng.random_range(0..=2 * pad) - pad, rng.random_range(0..=2 * pad) - pad))
        .collect();
    shift_images(images, pad, &shifts)
}

/// Each image of `images` [N, C, H, W] moved by its (row, column) offset of `shifts`, each in
/// −pad..=pad, the edge pixels repeated into what it uncovers ([`random_shift`] with the offsets
/// given).
pub fn shift_images(images: &Tensor, pad: i64, shifts: &[(i64, i64)]) -> Tensor {
    if pad == 0 || images.numel() == 0 {
        return images.shallow_clone();
    }
    let bytes = images.device() == Device::Cpu && images.kind() == Kind::Uint8;
    if bytes && images.dim() == 4 {
        return crate::fused::shift_bytes(images, shifts);
    }
    let size = images.size();
    let (h, w) = (size[2], size[3]);
    let padded = images.to_kind(Kind::Float).pad([pad, pad, pad, pad], "replicate", None);
    let crops: Vec<Tensor> = shifts
        .iter()
        .enumerate()
        .map(|(i, &(dy, dx))| padded.get(i as i64).narrow(1, dy + pad, h).narrow(2, dx + pad, w))
        .collect();
    Tensor::stack(&crops, 0).to_kind(images.kind())
}
