"""Secrets in the configuration: how strong an API token must be, and which keys are secret.

Pure functions, no I/O. A valid token is never locked out by the API's failed-authentication
limit (``api.auth``), so the token itself must be unguessable: at least
:data:`MIN_TOKEN_BITS` random bits, estimated from its length and the smallest usual
alphabet that holds it, and refused outright when it is visibly not random (mostly one
character, a repeated unit, a run of neighbouring characters).

The secret keys of the config (``api.token``, ``robot.rws.password``, ...) are found by
name (:func:`is_secret_key`), so a secret key added later is masked without a list to
keep: :func:`redact` masks them in a dumped config.
"""

from __future__ import annotations

import itertools
import math
import re
import string
from collections import Counter
from typing import Any, Final

#: The least estimated randomness of an API token, bits.
MIN_TOKEN_BITS: Final = 128

#: How to make a good token, for the messages that refuse a weak one.
GENERATE_HINT: Final = (
    'generate one with: python -c "import secrets; print(secrets.token_urlsafe(32))"'
)

#: What a masked secret reads as in printed output.
MASK: Final = "<secret, not shown>"

_HEX: Final = frozenset(string.hexdigits)
_BASE64: Final = frozenset(string.ascii_letters + string.digits + "-_+/=")
_PRINTABLE: Final = frozenset(chr(c) for c in range(0x21, 0x7F))  # no space

# Field names that hold a secret: a password, a token, a key. Anchored at the end, so
# ``token_file`` (a path) and ``username`` are not secrets.
_SECRET_NAME: Final = re.compile(
    r"(^|_)(password|passwd|passphrase|secret|token|api_key|apikey|private_key)$"
)


def bits_per_char(token: str) -> float:
    """The randomness one character of ``token`` can carry (bits): that of the smallest
    usual alphabet holding every character (hex 4, base64 6, printable ASCII log2 94)."""
    chars = set(token)
    if chars <= _HEX:
        return 4.0
    if chars <= _BASE64:
        return 6.0
    return math.log2(len(_PRINTABLE))


def token_bits(token: str) -> float:
    """The most randomness ``token`` can hold (bits): its length times :func:`bits_per_char`.

    An upper bound: ``"a" * 40`` reaches it too, which :func:`token_problem` refuses on
    other grounds.
    """
    return len(token) * bits_per_char(token) if token else 0.0


def _periodic(token: str) -> bool:
    """Whether ``token`` is a unit of at most half its length repeated (``abcabcab``)."""
    return any(token[p:] == token[:-p] for p in range(1, len(token) // 2 + 1))


def token_problem(token: str) -> str | None:
    """Why ``token`` is not a safe API token, as a sentence fragment; None when it is.

    The rule: printable ASCII without spaces; at least :data:`MIN_TOKEN_BITS` bits by
    :func:`token_bits` (32 hex, 22 base64url or 20 other characters); no character making
    up half of it; not one unit repeated; not mostly a run of equal or neighbouring
    characters (``abcdef...``). A random token (``secrets.token_urlsafe(32)``,
    ``secrets.token_hex(16)``) passes except with negligible probability.
    """
    if not token or any(c not in _PRINTABLE for c in token):
        return "must be printable ASCII without spaces"
    bits = token_bits(token)
    if bits < MIN_TOKEN_BITS:
        return (
            f"has at most {bits:.0f} random bits ({len(token)} characters); it needs "
            f"{MIN_TOKEN_BITS}: at least 32 hex, 22 base64url or 20 other characters"
        )
    # The messages never quote the token: even a weak one is a secret.
    if 2 * Counter(token).most_common(1)[0][1] >= len(token):
        return "is mostly one character, not random"
    if _periodic(token):
        return "is one short unit repeated, not random"
    steps = [abs(ord(b) - ord(a)) <= 1 for a, b in itertools.pairwise(token)]
    if 4 * sum(steps) >= 3 * len(steps):
        return "is a run of equal or neighbouring characters, not random"
    return None


def is_secret_key(name: str) -> bool:
    """Whether a config field of this name holds a secret (``token``, ``password``, ...)."""
    return _SECRET_NAME.search(name.lower()) is not None


def redact(data: Any) -> Any:
    """A copy of a dumped config (dicts, lists, scalars) with every secret key's value that
    is set replaced by :data:`MASK`; an unset one (None) stays None."""
    if isinstance(data, dict):
        return {
            k: (MASK if data[k] is not None else None)
            if isinstance(k, str) and is_secret_key(k)
            else redact(data[k])
            for k in data
        }
    if isinstance(data, list | tuple):
        return [redact(v) for v in data]
    return data


def secret_values(data: Any) -> list[str]:
    """Every set secret's value in a dumped config, longest first (to mask the longer of two
    overlapping ones whole)."""
    found: set[str] = set()

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if isinstance(k, str) and is_secret_key(k) and isinstance(v, str) and v:
                    found.add(v)
                else:
                    walk(v)
        elif isinstance(node, list | tuple):
            for v in node:
                walk(v)

    walk(data)
    return sorted(found, key=len, reverse=True)


#: Secrets shorter than this are not masked inside free text: a one-letter password would
#: mask every such letter of every message.
MIN_MASKED_LEN: Final = 4


def mask_text(text: str, secrets: list[str]) -> str:
    """``text`` with every occurrence of each of ``secrets`` (those of at least
    :data:`MIN_MASKED_LEN` characters) replaced by :data:`MASK`."""
    for value in secrets:
        if len(value) >= MIN_MASKED_LEN:
            text = text.replace(value, MASK)
    return text


def mask_strings(data: Any, secrets: list[str]) -> Any:
    """A copy of JSON-like ``data`` with :func:`mask_text` applied to every string in it
    (keys included)."""
    if isinstance(data, str):
        return mask_text(data, secrets)
    if isinstance(data, dict):
        return {mask_strings(k, secrets): mask_strings(v, secrets) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return [mask_strings(v, secrets) for v in data]
    return data
