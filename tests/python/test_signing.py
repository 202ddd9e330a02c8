"""Signed requests in Python (fowm.signing, PyNaCl): the bytes signed are the Rust side's, byte for byte
(the figures of fowm-client's signing test), and a signed caller is checked as fowm-server checks one."""

from __future__ import annotations

from nacl.signing import SigningKey

from fowm import signing

KEY = SigningKey(bytes([7] * 32))
REQUEST_SIGNATURE = ("3a48616550ce3627fb860c740f48f4c8527381c962d0c00daa8ce8541b515b7b"
                     "6b1a541b2b27897c1c42ab3369d4fbb7bcb3347ec0e725eedb75cc0795e6150c")
REPLY_SIGNATURE = ("773bdd13cdcf2fa1d84f13ca2dbb6f9ecfae9c05f3ca1e41750763433f176895"
                   "c2ef02bed935b4adbc1abc401b48a3c138b57335dfee9e2857327821dc1bd708")


def test_signatures_match_the_rust_sides_byte_for_byte():
    assert bytes(KEY.verify_key).hex() == "ea4a6c63e29c520abef5507b132ec5f9954776aebebe7b92421eea691446d22c"
    message = signing.request_message("fowm/srv/a/env/x/step", 1000, 42, b"body")
    signature = KEY.sign(message).signature
    assert signature.hex() == REQUEST_SIGNATURE
    assert signing.seal(KEY, signature, True, b"reply")["signature"].hex() == REPLY_SIGNATURE


def test_a_signed_request_verifies_and_any_change_to_it_does_not():
    signer = bytes(KEY.verify_key)
    signature = bytes.fromhex(REQUEST_SIGNATURE)
    args = ("fowm/srv/a/env/x/step", 1000, 42, b"body")
    assert signing.verify_request(signer, signature, *args)
    for changed in [("fowm/srv/a/env/y/step", 1000, 42, b"body"), ("fowm/srv/a/env/x/step", 1001, 42, b"body"),
                    ("fowm/srv/a/env/x/step", 1000, 43, b"body"), ("fowm/srv/a/env/x/step", 1000, 42, b"bodY")]:
        assert not signing.verify_request(signer, signature, *changed)
    assert not signing.verify_request(bytes(SigningKey.generate().verify_key), signature, *args)


def test_a_signers_make_numbers_must_be_fresh_and_rise():
    import time

    fresh, signer = signing.Freshness(), b"\x01" * 32
    now = time.time_ns() // 1000 + 1_000
    assert fresh.check(signer, now) is None
    assert "used already" in (fresh.check(signer, now) or ("", ""))[1]
    assert fresh.check(signer, now + 10) is None
    assert fresh.check(signer, now + 3) is None, "out of order within the window"
    assert fresh.check(signer, now + 3) is not None, "but once"
    assert fresh.check(signer, now + 100) is None
    assert "more than 64 below" in (fresh.check(signer, now + 20) or ("", ""))[1]
    stale = fresh.check(b"\x02" * 32, now - (signing.FRESHNESS_S + 1) * 1_000_000)
    assert stale is not None and "from this server's clock" in stale[1]
    earlier_run = fresh.check(b"\x03" * 32, now - 60_000_000)
    assert earlier_run is not None and "before this server started" in earlier_run[1]
