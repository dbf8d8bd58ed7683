"""The token rule (>= 128 random bits, not visibly patterned) and the masking of secrets."""

from __future__ import annotations

import json
import re
import secrets
from typing import Any

from hypothesis import given
from hypothesis import strategies as st

from cell.config import config_schema, parse_config
from cell.core.credentials import (
    MASK,
    MIN_TOKEN_BITS,
    is_secret_key,
    mask_strings,
    redact,
    secret_values,
    token_bits,
    token_problem,
)

_URLSAFE = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_"


def test_the_alphabet_sets_the_bits_per_character() -> None:
    assert token_bits("0" * 32) == 128  # hex: 4 bits a character
    assert token_bits("g" * 22) == 132  # base64url: 6
    assert token_bits("!" * 20) > 128  # any printable ASCII: log2(94) = 6.55
    assert token_bits("") == 0


@given(st.text(alphabet="0123456789abcdef", min_size=32, max_size=32))
def test_a_long_enough_hex_token_fails_only_for_a_visible_pattern(token: str) -> None:
    problem = token_problem(token)
    assert problem is None or "random bits" not in problem


@given(st.text(alphabet=_URLSAFE, min_size=0, max_size=21))
def test_under_22_base64url_characters_is_never_enough(token: str) -> None:
    assert token_problem(token) is not None


@given(st.text(alphabet=_URLSAFE, min_size=1, max_size=8), st.integers(min_value=2, max_value=12))
def test_a_repeated_unit_is_refused(unit: str, times: int) -> None:
    token = unit * times
    if token_bits(token) >= MIN_TOKEN_BITS:
        assert token_problem(token) is not None


def test_tokens_made_by_secrets_pass() -> None:
    # The shortest that carry 128 bits, and the recommended one. A random token is refused
    # only with negligible probability (a char in half of it, a 32-hex token: ~1e-9).
    for _ in range(2000):
        for token in (secrets.token_hex(16), secrets.token_urlsafe(16), secrets.token_urlsafe(32)):
            assert token_problem(token) is None, token


def test_secret_keys_are_found_by_name() -> None:
    for name in ("token", "password", "api_key", "client_secret", "rws_password"):
        assert is_secret_key(name), name
    for name in ("token_file", "username", "passwords_allowed", "tokenizer", "url"):
        assert not is_secret_key(name), name


def test_every_secret_of_the_config_schema_is_masked() -> None:
    """Every key of the config whose name says password, secret or token is one that
    redact masks: a secret key added later is masked without a list to keep."""
    names: set[str] = set()

    def walk(schema: object) -> None:
        if isinstance(schema, dict):
            names.update(schema.get("properties", {}))
            for value in schema.values():
                walk(value)
        elif isinstance(schema, list):
            for value in schema:
                walk(value)

    walk(config_schema())
    assert {"password", "token", "token_file"} <= names  # robot.rws.password, api.token
    for name in names:
        if re.search("pass|secret", name) or name.endswith("token"):
            assert is_secret_key(name), name


def test_redact_masks_set_secrets_and_leaves_the_rest() -> None:
    data: dict[str, Any] = {
        "api": {"token": "abc", "token_file": "var/api-token"},
        "robot": {"rws": {"username": "u", "password": "hunter2"}},
        "cameras": [{"name": "a", "secret": None}],
    }
    out = redact(data)
    assert out["api"] == {"token": MASK, "token_file": "var/api-token"}
    assert out["robot"]["rws"] == {"username": "u", "password": MASK}
    assert out["cameras"] == [{"name": "a", "secret": None}]
    assert data["robot"]["rws"]["password"] == "hunter2"  # a copy


def test_an_abb_config_has_its_password_and_token_masked() -> None:
    cfg = parse_config(
        {
            "robot": {"driver": "abb", "rws": {"password": "Pa55-rws"}},
            "api": {"token": "Wd8sLq2Zr5Xn1Kc7Bv4Tm9"},
            "cameras": [{"name": "left", "source": "sim", "position": [3.2, -0.96, 1.3]}],
        }
    )
    dumped = cfg.model_dump(mode="json")
    assert secret_values(dumped) == ["Wd8sLq2Zr5Xn1Kc7Bv4Tm9", "Pa55-rws"]
    assert "Pa55-rws" not in json.dumps(redact(dumped))
    # nor in a repr that a log or a traceback shows
    assert "Pa55-rws" not in repr(cfg) and "Wd8sLq2Zr5Xn1Kc7Bv4Tm9" not in repr(cfg)


def test_mask_strings_masks_secrets_inside_text_longest_first() -> None:
    data = {"faults": [{"message": "RWS refused user:Pa55-rws-long at /rw"}], "n": 3}
    out = mask_strings(data, ["Pa55-rws-long", "Pa55"])
    assert out == {"faults": [{"message": f"RWS refused user:{MASK} at /rw"}], "n": 3}
    assert mask_strings({"m": "a b c"}, ["a"]) == {"m": "a b c"}  # too short to mask in text
