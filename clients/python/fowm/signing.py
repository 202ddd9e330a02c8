"""Signed requests (docs/protocol.md, "Signed requests"), with PyNaCl's Ed25519: the bytes a client
signs for a request and a server for its reply, checking a signed caller, and sealing a reply.

The layouts are fowm-proto's (`fowm_proto::signing`), byte for byte:
request = REQUEST_TAG, len(key_expr) as u32 LE, key_expr, timeout_ms u64 LE, request u64 LE, sha256(body);
reply = REPLY_TAG, the request's 64-byte signature, 1 (a reply) or 0 (an error), sha256(reply body).
"""

from __future__ import annotations

import hashlib
import os
import struct
import threading
import time

import msgpack
from nacl.exceptions import BadSignatureError
from nacl.signing import SigningKey, VerifyKey

REQUEST_TAG = b"fowm-request-1\0"
REPLY_TAG = b"fowm-reply-1\0"
# How far a signed make's request number (the client's clock in µs) may be from the server's, in s.
FRESHNESS_S = 300


def request_message(key_expr: str, timeout_ms: int, request: int, body: bytes) -> bytes:
    """The bytes a signed client signs for a request to `key_expr` carrying `body`."""
    key = key_expr.encode()
    return (REQUEST_TAG + struct.pack("<I", len(key)) + key + struct.pack("<QQ", timeout_ms, request)
            + hashlib.sha256(body).digest())


def reply_message(request_signature: bytes, ok: bool, body: bytes) -> bytes:
    """The bytes a server signs for its reply (`ok`) or error (its encoded bytes) to a signed request."""
    return REPLY_TAG + request_signature + (b"\x01" if ok else b"\x00") + hashlib.sha256(body).digest()


def verify_request(signer: bytes, signature: bytes, key_expr: str, timeout_ms: int, request: int,
                   body: bytes) -> bool:
    """Whether `signature` is `signer`'s signature of the request."""
    try:
        VerifyKey(signer).verify(request_message(key_expr, timeout_ms, request, body), signature)
        return True
    except (BadSignatureError, ValueError):
        return False


def seal(key: SigningKey, request_signature: bytes, ok: bool, body: bytes) -> dict:
    """The seal {server, signature} of a reply to the request signed `request_signature`."""
    signature = key.sign(reply_message(request_signature, ok, body)).signature
    return {"server": bytes(key.verify_key), "signature": signature}


def sealed_error(key: SigningKey, request_signature: bytes, error: bytes) -> bytes:
    """An error reply to a signed request: the encoded error and its seal."""
    return msgpack.packb({"error": error, "seal": seal(key, request_signature, False, error)})


SECRET_FILE_TAG = "fowm-ed25519-secret"


def read_secret_key_file(path: str) -> bytes:
    """The 32-byte seed in a secret key file of `fowm-server keygen` ("fowm-ed25519-secret HEX"); the
    error names the file, never its content."""
    words = open(path).read().split()
    if len(words) != 2 or words[0] != SECRET_FILE_TAG or len(words[1]) != 64:
        raise ValueError(f"{path} is not a secret key file of fowm-server keygen (\"{SECRET_FILE_TAG} <64 hex digits>\")")
    try:
        return bytes.fromhex(words[1])
    except ValueError:
        raise ValueError(f"{path} is not a secret key file of fowm-server keygen") from None


def read_or_create_identity(path: str) -> bytes:
    """The 32-byte seed in the identity key file `path` ("fowm-ed25519-secret HEX", as `fowm-server
    keygen` writes), or a new one written there (mode 0600, atomically) if the file is missing."""
    if os.path.exists(path):
        return read_secret_key_file(path)
    seed = bytes(SigningKey.generate())
    temporary = f"{path}.tmp-{os.getpid()}"
    fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f"{SECRET_FILE_TAG} {seed.hex()}\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)
    return seed


# Signers remembered at once, and how far below a signer's highest number a request may still come, once.
MAX_SIGNERS, WINDOW = 65_536, 64


class Freshness:
    """Replays of signed makes refused, as fowm-client's `freshness`: a number (the client's clock in
    µs) further than FRESHNESS_S from the server's clock, from before the server started, or one the
    signer used already (out of order by up to WINDOW is fine). Env operations are guarded per env."""

    def __init__(self) -> None:
        self._seen: dict[bytes, tuple[int, int]] = {}  # signer -> (highest, bit k: highest - 1 - k came)
        self._lock = threading.Lock()
        self._started = time.time_ns() // 1000

    def check(self, signer: bytes, request: int) -> tuple[str, str] | None:
        """(wire error code, why) the request is refused, or None (it is then remembered)."""
        now, window = time.time_ns() // 1000, FRESHNESS_S * 1_000_000
        if abs(request - now) > window:
            return "bad_request", (f"the signed request's number (its client's clock) is {abs(request - now) // 1_000_000} s "
                                   f"from this server's clock, more than {FRESHNESS_S} s: a replayed request, or a clock "
                                   "that is off")
        if request < self._started:
            return "bad_request", ("the signed request's number (its client's clock) is from before this server started: a "
                                   "request to an earlier run replayed, or a clock behind this one's")
        with self._lock:
            if signer not in self._seen and len(self._seen) >= MAX_SIGNERS:
                self._seen = {k: v for k, v in self._seen.items() if v[0] + window >= now}
                if len(self._seen) >= MAX_SIGNERS:
                    return "busy", "too many signers made requests lately; retry shortly"
            highest, below = self._seen.get(signer, (0, 0))
            if request > highest:
                shift = request - highest
                below = ((below << shift) | (1 << (shift - 1))) & ((1 << WINDOW) - 1) if shift <= WINDOW else 0
                self._seen[signer] = (request, below)
                return None
            back = highest - request
            if back == 0 or back > WINDOW or below & (1 << (back - 1)):
                return "bad_request", (f"request number {request} was used already, or is more than {WINDOW} below this "
                                       f"signer's highest ({highest}): a replayed request")
            self._seen[signer] = (highest, below | (1 << (back - 1)))
        return None
