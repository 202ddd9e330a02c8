"""The wire's constants and the task table, generated from the Rust side.

From fowm-proto, fowm-envs and fowm-server's default limits, by `fowm-server python-constants`: do not edit.
`make constants` regenerates it; fowm-server's `python::tests` fails while it is stale.
"""

# The protocol version servers report in info.
PROTOCOL_VERSION = "2"
# The namespace key expressions start with by default.
DEFAULT_NAMESPACE = "fowm"
# The largest request body a server accepts, in bytes.
MAX_REQUEST_BYTES = 1048576
# The largest caller attachment a server accepts, in bytes.
MAX_ATTACHMENT_BYTES = 1024
# The longest timeout a caller may ask a server to honour, in ms.
MAX_TIMEOUT_MS = 3600000
# How long a listener waits for a new connection's handshake, in ms.
ACCEPT_TIMEOUT_MS = 2000
# Connections a listener lets be mid-handshake at once.
ACCEPT_PENDING = 256
# The most items one batch may hold.
MAX_BATCH_ITEMS = 1024
# The largest image_size of make.
MAX_IMAGE_SIZE = 1024
# The largest action_repeat of make.
MAX_ACTION_REPEAT = 50
# The largest frame_stack of make.
MAX_FRAME_STACK = 16
# A server's largest reply by default, in bytes.
MAX_REPLY_BYTES = 67108864
# The memory a server's envs may hold together by default, in bytes.
MEMORY_BUDGET = 8589934592
# The memory one client's envs may hold by default, in bytes.
CLIENT_MEMORY_BUDGET = 2147483648
# The memory an env is priced at before its frames, in bytes.
BASE_ENV_BYTES = 8388608
# Jobs that may wait in one env's queue by default.
QUEUE_PER_ENV = 8
# Jobs one client may have queued or running by default.
QUEUED_PER_CLIENT = 64
# The observation modes of make.
OBS_MODES = (
    "state",
    "rgb",
    "all",
)
# The codes of error replies.
ERROR_CODES = (
    "bad_request",
    "unknown_task",
    "unknown_env",
    "invalid_action",
    "episode_over",
    "too_many_envs",
    "too_large",
    "busy",
    "simulation_unstable",
    "robot_error",
    "internal",
    "timeout",
    "unavailable",
)
# Env steps per episode of each task with the default options.
EPISODE_STEPS = {
    "xarm/reach": 50,
    "xarm/push": 50,
    "xarm/lift": 50,
    "xarm/pick": 50,
    "xarm/peg_in_box": 50,
    "xarm/push-cube": 50,
    "xarm/push-cube-bright": 50,
    "xarm/push-cube-obstacle": 50,
    "xarm/push-sphere": 50,
    "xarm/push-sphere-bright": 50,
    "xarm/push-sphere-obstacle": 50,
    "xarm/push-cylinder": 50,
    "xarm/push-cylinder-bright": 50,
    "xarm/push-cylinder-obstacle": 50,
    "d4rl/hopper": 1000,
    "d4rl/antmaze-medium": 1000,
    "real/xarm7-reach": 50,
    "real/xarm7-pick": 50,
}
# The tasks every fowm-server hosts.
TASKS = (
    "xarm/reach",
    "xarm/push",
    "xarm/lift",
    "xarm/pick",
    "xarm/peg_in_box",
    "xarm/push-cube",
    "xarm/push-cube-bright",
    "xarm/push-cube-obstacle",
    "xarm/push-sphere",
    "xarm/push-sphere-bright",
    "xarm/push-sphere-obstacle",
    "xarm/push-cylinder",
    "xarm/push-cylinder-bright",
    "xarm/push-cylinder-obstacle",
    "d4rl/hopper",
    "d4rl/antmaze-medium",
    "real/xarm7-reach",
    "real/xarm7-pick",
)
