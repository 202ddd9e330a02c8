//! Error codes and the error reply: one error type for envs, the server and clients.

use serde::{Deserialize, Serialize};
use std::fmt;

/// What went wrong, as a stable machine-readable code (snake_case on the wire).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The request could not be decoded, or a field has a wrong type or value.
    BadRequest,
    /// The requested task is not registered.
    UnknownTask,
    /// No env instance has the given id (it was never made, or was closed).
    UnknownEnv,
    /// The action has the wrong length, or holds NaN or infinite values.
    InvalidAction,
    /// The env has no episode in progress: call reset first.
    EpisodeOver,
    /// The server already hosts its limit of env instances (`--max-envs`).
    TooManyEnvs,
    /// The request body, the reply, or the memory the make options need is larger than the
    /// server accepts.
    TooLarge,
    /// The env's queue, or the client's share of the server's queued work, is full: retry later.
    Busy,
    /// The physics diverged (MuJoCo flagged a bad state or control): the episode ended; reset.
    SimulationUnstable,
    /// The robot's controller reported an error, its connection failed, or a safety stop (e-stop,
    /// watchdog) ended the episode: the arm is stopped; reset to go on.
    RobotError,
    /// The server failed while serving a valid request.
    Internal,
    /// Client side only: no reply came within the timeout.
    Timeout,
    /// Client side only: the transport failed or no server is reachable.
    Unavailable,
}

impl ErrorCode {
    /// Every code, in the protocol's order.
    pub const ALL: [ErrorCode; 13] = [
        ErrorCode::BadRequest,
        ErrorCode::UnknownTask,
        ErrorCode::UnknownEnv,
        ErrorCode::InvalidAction,
        ErrorCode::EpisodeOver,
        ErrorCode::TooManyEnvs,
        ErrorCode::TooLarge,
        ErrorCode::Busy,
        ErrorCode::SimulationUnstable,
        ErrorCode::RobotError,
        ErrorCode::Internal,
        ErrorCode::Timeout,
        ErrorCode::Unavailable,
    ];

    /// The wire name of the code.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::BadRequest => "bad_request",
            ErrorCode::UnknownTask => "unknown_task",
            ErrorCode::UnknownEnv => "unknown_env",
            ErrorCode::InvalidAction => "invalid_action",
            ErrorCode::EpisodeOver => "episode_over",
            ErrorCode::TooManyEnvs => "too_many_envs",
            ErrorCode::TooLarge => "too_large",
            ErrorCode::Busy => "busy",
            ErrorCode::SimulationUnstable => "simulation_unstable",
            ErrorCode::RobotError => "robot_error",
            ErrorCode::Internal => "internal",
            ErrorCode::Timeout => "timeout",
            ErrorCode::Unavailable => "unavailable",
        }
    }
}

impl fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An error with its code and a message for people; also the body of an error reply.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[error("{code}: {message}")]
#[serde(deny_unknown_fields)]
pub struct Error {
    pub code: ErrorCode,
    pub message: String,
}

impl Error {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self { code, message: message.into() }
    }

    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::BadRequest, message)
    }

    pub fn invalid_action(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::InvalidAction, message)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::Internal, message)
    }
}
