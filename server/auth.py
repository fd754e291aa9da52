"""Tokens: the experimenter's (stored only as a hash) and signed, scoped device/join tokens."""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import secrets
from dataclasses import dataclass

from storage.db import Database

_EXPERIMENTER_KEY = "experimenter_token_sha256"
_SIGNING_KEY = "token_signing_key"


def sha256_hex(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


@dataclass(frozen=True)
class Claims:
    role: str  # "world" | "robot" | "phone"
    session_id: str
    participant_id: str | None = None


class Tokens:
    """HMAC-SHA256 signed tokens: `st1.<payload>.<signature>`, scoped to a session and role."""

    def __init__(self, key: bytes):
        self._key = key

    def issue(self, claims: Claims) -> str:
        payload = _b64(
            json.dumps(
                {"r": claims.role, "s": claims.session_id, "p": claims.participant_id},
                separators=(",", ":"),
            ).encode()
        )
        return f"st1.{payload}.{self._sign(payload)}"

    def verify(self, token: str) -> Claims | None:
        try:
            version, payload, signature = token.split(".")
            if version != "st1" or not hmac.compare_digest(signature, self._sign(payload)):
                return None
            data = json.loads(_unb64(payload))
            return Claims(role=data["r"], session_id=data["s"], participant_id=data["p"])
        except (ValueError, KeyError, TypeError):
            return None

    def _sign(self, payload: str) -> str:
        return _b64(hmac.new(self._key, payload.encode(), hashlib.sha256).digest())


class ExperimenterAuth:
    def __init__(self, token_hash: str):
        self._hash = token_hash

    def check(self, token: str | None) -> bool:
        return token is not None and hmac.compare_digest(sha256_hex(token), self._hash)


def setup_auth(
    db: Database, configured_token: str | None
) -> tuple[ExperimenterAuth, Tokens, str | None]:
    """Return the experimenter check, the token signer, and a newly generated experimenter token
    (to print once) when none was configured or stored before."""
    key = db.set_secret_once(key=_SIGNING_KEY, value=secrets.token_hex(32))
    tokens = Tokens(bytes.fromhex(key))
    if configured_token:
        return ExperimenterAuth(sha256_hex(configured_token)), tokens, None
    stored = db.get_secret(key=_EXPERIMENTER_KEY)
    if stored is not None:
        return ExperimenterAuth(stored), tokens, None
    token = secrets.token_urlsafe(24)
    stored = db.set_secret_once(key=_EXPERIMENTER_KEY, value=sha256_hex(token))
    return ExperimenterAuth(stored), tokens, token if stored == sha256_hex(token) else None
