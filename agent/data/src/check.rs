//! Validation of a dataset: every problem, with the file and the index where it is.

use crate::chunk::{f32s, Chunk};
use crate::format::{self, ChunkEntry, Manifest};
use safetensors::Dtype;
use std::fmt;
use std::path::Path;

/// One thing wrong with a dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct Problem {
    /// The file it is in (`manifest.json` or a chunk).
    pub file: String,
    /// Where in the file: a tensor and index, or empty.
    pub location: String,
    pub message: String,
}

impl Problem {
    fn new(file: &str, location: impl Into<String>, message: impl Into<String>) -> Self {
        Self { file: file.to_owned(), location: location.into(), message: message.into() }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.location.is_empty() {
            true => write!(f, "{}: {}", self.file, self.message),
            false => write!(f, "{} {}: {}", self.file, self.location, self.message),
        }
    }
}

/// How many indices a problem that repeats lists before it only counts.
const LISTED: usize = 5;

/// Checks the dataset in `dir` completely: the manifest, each chunk's layout against it, and the
/// contents (finite numbers, actions in bounds, episode boundaries). Never fails: what cannot be
/// read is itself a problem.
pub fn check(dir: &Path) -> Vec<Problem> {
    let manifest = match Manifest::read(dir) {
        Ok(m) => m,
        Err(e) => return vec![Problem::new(format::MANIFEST, "", format!("{e:#}"))],
    };
    let mut problems = Vec::new();
    for entry in &manifest.chunks {
        match Chunk::map(dir, &entry.file) {
            Ok(mut chunk) => {
                let layout = layout(&manifest, entry, &chunk);
                let sound = layout.is_empty();
                problems.extend(layout);
                chunk.keep_first(entry.episodes);
                if sound {
                    problems.extend(contents(&manifest, &chunk));
                }
            }
            Err(e) => problems.push(Problem::new(&entry.file, "", format!("{e:#}"))),
        }
    }
    let sum = |f: fn(&ChunkEntry) -> usize| manifest.chunks.iter().map(f).sum::<usize>();
    for (name, total, listed) in [
        ("episodes", manifest.episodes, sum(|c| c.episodes)),
        ("steps", manifest.steps, sum(|c| c.steps)),
        ("successes", manifest.successes, sum(|c| c.successes)),
    ] {
        if total != listed {
            problems.push(Problem::new(
                format::MANIFEST,
                name,
                format!("says {total}, its chunks add up to {listed}"),
            ));
        }
    }
    problems
}

/// Whether `chunk` holds the episodes `entry` lists (first, and possibly more after them that a
/// crash kept out of the manifest) and the tensors `manifest` promises, with their dtypes and shapes.
pub(super) fn layout(manifest: &Manifest, entry: &ChunkEntry, chunk: &Chunk) -> Vec<Problem> {
    let file = &entry.file;
    let mut problems = Vec::new();
    let steps = chunk.steps();
    let episodes = chunk.episodes.len();
    let listed_steps =
        chunk.episodes.get(..entry.episodes).map(|listed| listed.last().map_or(0, |r| r.end));
    if listed_steps != Some(entry.steps) {
        problems.push(Problem::new(
            file,
            format::EPISODE_LENGTH,
            format!(
                "holds {episodes} episodes of {steps} steps, the manifest says {} of {}",
                entry.episodes, entry.steps
            ),
        ));
    }
    let mut expect = |name: &str, dtype: Dtype, shape: Vec<usize>| match chunk.tensor(name) {
        None => problems.push(Problem::new(file, name, "tensor is missing")),
        Some(place) if place.dtype != dtype || place.shape != shape => problems.push(Problem::new(
            file,
            name,
            format!("is {:?} {:?}, expected {dtype:?} {shape:?}", place.dtype, place.shape),
        )),
        Some(_) => {}
    };
    for (key, spec) in &manifest.observations {
        let mut shape = vec![steps + episodes];
        shape.extend(&spec.shape);
        expect(&format::obs_tensor(key), format::dtype_of(spec.dtype), shape);
    }
    expect(format::ACTION, Dtype::F32, vec![steps, manifest.action_dim()]);
    expect(format::REWARD, Dtype::F32, vec![steps]);
    expect(format::TERMINATED, Dtype::U8, vec![steps]);
    expect(format::TRUNCATED, Dtype::U8, vec![steps]);
    if manifest.has_success {
        expect(format::SUCCESS, Dtype::U8, vec![steps]);
    }
    problems
}

/// Problems in a well-laid-out chunk's numbers and flags.
fn contents(manifest: &Manifest, chunk: &Chunk) -> Vec<Problem> {
    let file = &chunk.file;
    let mut problems = Vec::new();
    let mut report = |name: &str, what: &str, indices: Vec<usize>| {
        if !indices.is_empty() {
            let listed: Vec<String> = indices.iter().take(LISTED).map(|i| i.to_string()).collect();
            let more = if indices.len() > LISTED {
                format!(" (and {} more)", indices.len() - LISTED)
            } else {
                String::new()
            };
            problems.push(Problem::new(
                file,
                format!("{name}[{}]{more}", listed.join(", ")),
                what.to_owned(),
            ));
        }
    };
    let float_tensors = manifest
        .observations
        .iter()
        .filter(|(_, spec)| spec.dtype != fowm_proto::DType::Uint8)
        .map(|(key, spec)| (format::obs_tensor(key), spec.row_len()))
        .chain([
            (format::ACTION.to_owned(), manifest.action_dim()),
            (format::REWARD.to_owned(), 1),
        ]);
    for (name, row_len) in float_tensors {
        let values = f32s(chunk.data(&name));
        let rows: Vec<usize> = (0..values.len() / row_len.max(1))
            .filter(|r| values[r * row_len..(r + 1) * row_len].iter().any(|x| !x.is_finite()))
            .collect();
        report(&name, "not a finite number (NaN or infinite)", rows);
    }
    let actions = f32s(chunk.data(format::ACTION));
    let dim = manifest.action_dim();
    let outside: Vec<usize> = (0..chunk.steps())
        .filter(|&s| {
            (0..dim).any(|j| {
                let a = actions[s * dim + j];
                a.is_finite() && (a < manifest.action_low[j] || a > manifest.action_high[j])
            })
        })
        .collect();
    report(
        format::ACTION,
        &format!(
            "outside the action bounds [{:?}, {:?}]",
            manifest.action_low, manifest.action_high
        ),
        outside,
    );
    let terminated = chunk.data(format::TERMINATED);
    let truncated = chunk.data(format::TRUNCATED);
    let flags: Vec<usize> =
        (0..chunk.steps()).filter(|&s| terminated[s] > 1 || truncated[s] > 1).collect();
    report("terminated/truncated", "flags must be 0 or 1", flags);
    let mut early = Vec::new();
    let mut unfinished = Vec::new();
    for (e, steps) in chunk.episodes.iter().enumerate() {
        let ends = |s: usize| terminated[s] + truncated[s] > 0;
        early.extend(steps.clone().take(steps.len() - 1).filter(|&s| ends(s)));
        if !ends(steps.end - 1) {
            unfinished.push(e);
        }
    }
    report(
        "terminated/truncated",
        "an episode ends before its last step (broken episode boundaries)",
        early,
    );
    report(
        format::EPISODE_LENGTH,
        "episode's last step is neither terminated nor truncated",
        unfinished,
    );
    problems
}
