//! Reward providers of the real tasks, chosen per deployment: `vision` (colour segmentation of the
//! camera image), `operator` (a person's labels, over zenoh or at the terminal) and `twin` (the
//! twin's ground truth). Rewards follow seed B.1: reach 1 when the held red prism is above the blue
//! target, else 0; pick 1 when lifted, 0.5 when grasped, else 0.

use super::sidecar::SideChannel;
use fowm_proto::Error;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock, Weak};

/// Which real task a reward is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RealTaskKind {
    Reach,
    Pick,
}

/// What a provider sees after each step.
pub struct RewardInput<'a> {
    pub task: RealTaskKind,
    /// The observation's camera image, 3×size×size, channels first.
    pub image: &'a [u8],
    pub size: usize,
    /// The gripper holds something (it stopped closing before it closed).
    pub gripper_stuck: bool,
}

/// A step's reward and whether the task is solved.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardOutcome {
    pub reward: f64,
    pub success: bool,
}

impl RewardOutcome {
    fn of(reward: f64) -> Self {
        Self { reward, success: reward >= 1.0 }
    }
}

/// A source of rewards.
pub trait RewardProvider: Send {
    /// The provider's name in make options and step info.
    fn name(&self) -> &'static str;
    /// A new episode begins (after the reset routine, before its first observation).
    fn reset(&mut self) -> Result<(), Error> {
        Ok(())
    }
    /// The reward of the state just reached.
    fn reward(&mut self, input: &RewardInput) -> Result<RewardOutcome, Error>;
}

/// Ground truth from the twin's scene.
pub struct TwinReward {
    side: SideChannel,
    lift_height: f64,
}

impl TwinReward {
    pub fn new(side: SideChannel, lift_height: f64) -> Self {
        Self { side, lift_height }
    }
}

impl RewardProvider for TwinReward {
    fn name(&self) -> &'static str {
        "twin"
    }

    fn reward(&mut self, input: &RewardInput) -> Result<RewardOutcome, Error> {
        let truth = self.side.truth()?;
        let reward = match input.task {
            RealTaskKind::Reach => {
                let above = (0..2)
                    .all(|i| (truth.object[i] - truth.target[i]).abs() <= truth.target_half_size);
                if above {
                    1.0
                } else {
                    0.0
                }
            }
            RealTaskKind::Pick => {
                let lifted = truth.object[2] >= truth.object_start[2] + self.lift_height;
                match (truth.grasped, lifted) {
                    (true, true) => 1.0,
                    (true, false) => 0.5,
                    _ => 0.0,
                }
            }
        };
        Ok(RewardOutcome::of(reward))
    }
}

/// A colour to segment, by its dominant channel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Colour {
    Red,
    Green,
    Blue,
}

impl Colour {
    fn channel(self) -> usize {
        match self {
            Colour::Red => 0,
            Colour::Green => 1,
            Colour::Blue => 2,
        }
    }
}

/// The `vision` provider's calibration (docs/real-robot.md, "Calibrating the vision reward").
/// Fractions are of the image side, so they hold at any image size.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VisionCalibration {
    /// The object's colour (the red prism; green for the octagonal prism).
    pub object_colour: Colour,
    /// The reach target's colour.
    pub target_colour: Colour,
    /// A pixel is of a colour when that channel is at least this bright …
    pub min_value: u8,
    /// … and this many times brighter than each other channel.
    pub dominance: f64,
    /// Blobs smaller than this fraction of the image are noise.
    pub min_area: f64,
    /// Reach: the object's centroid lies within this horizontal distance of the target's …
    pub max_offset_x: f64,
    /// … and above it (smaller row) by at most this much.
    pub max_above: f64,
    /// Pick: lifted when the object's centroid has risen this much since the episode began.
    pub lift_rise: f64,
}

impl Default for VisionCalibration {
    fn default() -> Self {
        Self {
            object_colour: Colour::Red,
            target_colour: Colour::Blue,
            min_value: 60,
            dominance: 1.8,
            min_area: 0.0001,
            max_offset_x: 0.04,
            max_above: 0.1,
            lift_rise: 0.04,
        }
    }
}

/// A segmented blob: its pixel count and centroid (column, row), in fractions of the side.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Blob {
    pub area: f64,
    pub x: f64,
    pub y: f64,
}

impl VisionCalibration {
    /// Which pixels of a 3×size×size image are of `colour`.
    pub fn mask(&self, image: &[u8], size: usize, colour: Colour) -> Vec<bool> {
        let plane = size * size;
        let c = colour.channel();
        (0..plane)
            .map(|i| {
                let v = image[c * plane + i] as f64;
                let mut others = (0..3).filter(|&k| k != c).map(|k| image[k * plane + i] as f64);
                v >= self.min_value as f64 && others.all(|o| v >= self.dominance * o)
            })
            .collect()
    }

    /// The blob of `colour` in a 3×size×size image, if it is large enough.
    pub fn blob(&self, image: &[u8], size: usize, colour: Colour) -> Option<Blob> {
        let plane = size * size;
        let (mut count, mut sx, mut sy) = (0usize, 0usize, 0usize);
        for (i, _) in self.mask(image, size, colour).iter().enumerate().filter(|(_, &on)| on) {
            count += 1;
            sx += i % size;
            sy += i / size;
        }
        let area = count as f64 / plane as f64;
        (count > 0 && area >= self.min_area).then(|| Blob {
            area,
            x: (sx as f64 / count as f64 + 0.5) / size as f64,
            y: (sy as f64 / count as f64 + 0.5) / size as f64,
        })
    }
}

/// Colour segmentation of the camera image.
pub struct VisionReward {
    calibration: VisionCalibration,
    /// Pick: the object's centroid row in the episode's first frame.
    start_y: Option<f64>,
}

impl VisionReward {
    pub fn new(calibration: VisionCalibration) -> Self {
        Self { calibration, start_y: None }
    }
}

impl RewardProvider for VisionReward {
    fn name(&self) -> &'static str {
        "vision"
    }

    fn reset(&mut self) -> Result<(), Error> {
        self.start_y = None;
        Ok(())
    }

    fn reward(&mut self, input: &RewardInput) -> Result<RewardOutcome, Error> {
        let cal = &self.calibration;
        let object = cal.blob(input.image, input.size, cal.object_colour);
        let reward = match input.task {
            RealTaskKind::Reach => {
                let target = cal.blob(input.image, input.size, cal.target_colour);
                match (object, target) {
                    (Some(o), Some(t))
                        if (o.x - t.x).abs() <= cal.max_offset_x
                            && (0.0..=cal.max_above).contains(&(t.y - o.y)) =>
                    {
                        1.0
                    }
                    _ => 0.0,
                }
            }
            RealTaskKind::Pick => {
                let start = *self.start_y.get_or_insert(object.map_or(1.0, |o| o.y));
                let risen = object.is_some_and(|o| start - o.y >= cal.lift_rise);
                match (input.gripper_stuck, risen) {
                    (true, true) => 1.0,
                    (true, false) => 0.5,
                    _ => 0.0,
                }
            }
        };
        Ok(RewardOutcome::of(reward))
    }
}

/// The operator's current label (0, 0.5 or 1) for one arm's episode, set from outside the env:
/// the server forwards the admin's labels (over zenoh, or typed at its terminal). One board per
/// arm, alive while an env labelled by the operator holds that arm; its reset starts it at 0.
#[derive(Debug, Default)]
pub struct OperatorBoard {
    label: Mutex<f64>,
}

/// The live boards, by arm.
fn boards() -> &'static Mutex<HashMap<String, Weak<OperatorBoard>>> {
    static BOARDS: OnceLock<Mutex<HashMap<String, Weak<OperatorBoard>>>> = OnceLock::new();
    BOARDS.get_or_init(Default::default)
}

impl OperatorBoard {
    /// The board of `arm` (a controller's socket address), made when no env holds it.
    pub fn for_arm(arm: &str) -> Arc<OperatorBoard> {
        let mut boards = boards().lock().unwrap_or_else(|p| p.into_inner());
        boards.retain(|_, board| board.strong_count() > 0);
        if let Some(board) = boards.get(arm).and_then(Weak::upgrade) {
            return board;
        }
        let board = Arc::new(OperatorBoard::default());
        boards.insert(arm.to_owned(), Arc::downgrade(&board));
        board
    }

    /// Sets `label` on the board of `arm` (a controller address, `host:port`, under any name
    /// that resolves to it), or with none on the one live board; returns the arm. Refused when
    /// that arm has no env labelled by the operator, or with none named when several have.
    pub fn label(arm: Option<&str>, label: f64) -> Result<String, Error> {
        use std::net::ToSocketAddrs;
        let resolved: Vec<String> = match arm {
            Some(name) => name
                .to_socket_addrs()
                .map_err(|e| Error::bad_request(format!("arm {name}: {e}")))?
                .map(|a| a.to_string())
                .collect(),
            None => Vec::new(),
        };
        let mut live: Vec<(String, Arc<OperatorBoard>)> = boards()
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .filter_map(|(arm, board)| Some((arm.clone(), board.upgrade()?)))
            .collect();
        live.sort_by(|a, b| a.0.cmp(&b.0));
        let arms = || live.iter().map(|(a, _)| a.as_str()).collect::<Vec<_>>().join(", ");
        let (arm, board) = match arm {
            Some(arm) => live.iter().find(|(a, _)| resolved.contains(a)).ok_or_else(|| {
                Error::bad_request(format!(
                    "no env labelled by the operator holds arm {arm} (those that do: {})",
                    arms()
                ))
            })?,
            None => match live.as_slice() {
                [one] => one,
                [] => {
                    return Err(Error::bad_request(
                        "no env labelled by the operator is running: nothing to label",
                    ))
                }
                _ => {
                    return Err(Error::bad_request(format!(
                        "several arms are labelled by the operator: name one ({})",
                        arms()
                    )))
                }
            },
        };
        board.set(label)?;
        Ok(arm.clone())
    }

    /// Sets the label; only 0, 0.5 and 1 are labels.
    pub fn set(&self, label: f64) -> Result<(), Error> {
        if ![0.0, 0.5, 1.0].contains(&label) {
            return Err(Error::bad_request(format!(
                "operator label {label} is not one of 0, 0.5, 1"
            )));
        }
        *self.label.lock().unwrap_or_else(|p| p.into_inner()) = label;
        Ok(())
    }

    /// Parses a label as people type it: `1`/`success`/`s`, `0.5`/`grasped`/`g`, `0`/`fail`/`f`.
    pub fn parse(text: &str) -> Result<f64, Error> {
        match text.trim().to_ascii_lowercase().as_str() {
            "1" | "1.0" | "s" | "success" => Ok(1.0),
            "0.5" | ".5" | "g" | "grasped" => Ok(0.5),
            "0" | "0.0" | "f" | "fail" | "failure" => Ok(0.0),
            other => Err(Error::bad_request(format!(
                "operator label {other:?} is not one of 1/success, 0.5/grasped, 0/fail"
            ))),
        }
    }

    pub fn get(&self) -> f64 {
        *self.label.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A person's labels: each step's reward is the label in force; a new episode starts at 0.
pub struct OperatorReward {
    board: Arc<OperatorBoard>,
}

impl OperatorReward {
    pub fn new(board: Arc<OperatorBoard>) -> Self {
        Self { board }
    }
}

impl RewardProvider for OperatorReward {
    fn name(&self) -> &'static str {
        "operator"
    }

    fn reset(&mut self) -> Result<(), Error> {
        self.board.set(0.0)
    }

    fn reward(&mut self, _input: &RewardInput) -> Result<RewardOutcome, Error> {
        Ok(RewardOutcome::of(self.board.get()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `size`² image of grey with a `colour` square of side `side` at (x, y) (top-left corner).
    fn image_with(size: usize, squares: &[(Colour, usize, usize, usize)]) -> Vec<u8> {
        let plane = size * size;
        let mut image = vec![60u8; 3 * plane];
        for &(colour, x, y, side) in squares {
            for row in y..y + side {
                for col in x..x + side {
                    for c in 0..3 {
                        image[c * plane + row * size + col] =
                            if c == colour.channel() { 220 } else { 30 };
                    }
                }
            }
        }
        image
    }

    #[test]
    fn blobs_are_found_with_their_centroids() {
        let cal = VisionCalibration::default();
        let image = image_with(100, &[(Colour::Red, 10, 20, 10)]);
        let blob = cal.blob(&image, 100, Colour::Red).unwrap();
        assert!((blob.x - 0.15).abs() < 1e-9 && (blob.y - 0.25).abs() < 1e-9, "{blob:?}");
        assert!((blob.area - 0.01).abs() < 1e-9);
        assert!(cal.blob(&image, 100, Colour::Blue).is_none());
    }

    #[test]
    fn vision_reach_rewards_red_just_above_blue_only() {
        let mut vision = VisionReward::new(VisionCalibration::default());
        let mut reward = |squares: &[(Colour, usize, usize, usize)]| {
            let image = image_with(100, squares);
            let input = RewardInput {
                task: RealTaskKind::Reach,
                image: &image,
                size: 100,
                gripper_stuck: true,
            };
            vision.reward(&input).unwrap().reward
        };
        // Red centred 8 rows above blue's centre: above it; 30 columns off, or 20 rows up: not.
        assert_eq!(reward(&[(Colour::Blue, 40, 60, 10), (Colour::Red, 41, 53, 8)]), 1.0);
        assert_eq!(reward(&[(Colour::Blue, 40, 60, 10), (Colour::Red, 70, 53, 8)]), 0.0);
        assert_eq!(reward(&[(Colour::Blue, 40, 60, 10), (Colour::Red, 41, 41, 8)]), 0.0);
        assert_eq!(reward(&[(Colour::Blue, 40, 60, 10)]), 0.0);
    }

    #[test]
    fn operator_labels_are_checked_and_reset_each_episode() {
        let board = Arc::new(OperatorBoard::default());
        let mut operator = OperatorReward::new(board.clone());
        let image = vec![0u8; 3];
        let input =
            RewardInput { task: RealTaskKind::Pick, image: &image, size: 1, gripper_stuck: false };
        board.set(OperatorBoard::parse("grasped").unwrap()).unwrap();
        assert_eq!(operator.reward(&input).unwrap(), RewardOutcome { reward: 0.5, success: false });
        board.set(1.0).unwrap();
        assert!(operator.reward(&input).unwrap().success);
        operator.reset().unwrap();
        assert_eq!(operator.reward(&input).unwrap().reward, 0.0);
        assert!(board.set(0.7).is_err());
        assert!(OperatorBoard::parse("maybe").unwrap_err().message.contains("maybe"));
    }

    #[test]
    fn labels_go_to_one_arms_board_and_other_arms_resets_leave_it() {
        // Only this test makes boards in this test binary.
        assert!(OperatorBoard::label(None, 1.0).unwrap_err().message.contains("nothing to label"));
        let first = OperatorBoard::for_arm("127.0.0.1:5021");
        assert_eq!(OperatorBoard::label(None, 1.0).unwrap(), "127.0.0.1:5021");
        assert_eq!(first.get(), 1.0);
        let second = OperatorBoard::for_arm("127.0.0.1:5022");
        let mut second_reward = OperatorReward::new(second.clone());
        second_reward.reset().unwrap();
        assert_eq!(first.get(), 1.0, "another arm's reset leaves this arm's label");
        let err = OperatorBoard::label(None, 0.5).unwrap_err();
        assert!(
            err.message.contains("name one (127.0.0.1:5021, 127.0.0.1:5022)"),
            "{}",
            err.message
        );
        assert_eq!(OperatorBoard::label(Some("localhost:5022"), 0.5).unwrap(), "127.0.0.1:5022");
        assert_eq!((first.get(), second.get()), (1.0, 0.5));
        assert!(OperatorBoard::label(Some("127.0.0.1:5023"), 0.5).is_err());
        drop(second_reward);
        drop(second);
        assert_eq!(
            OperatorBoard::label(None, 0.0).unwrap(),
            "127.0.0.1:5021",
            "a closed arm's board is gone"
        );
    }
}
