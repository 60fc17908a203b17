"""PROTOCOL.md is the spec: its test vectors must match the codec byte for byte."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

import protocol as p
from protocol.vectors import BEGIN_MARKER, END_MARKER, render_markdown

SPEC_PATH = Path(p.__file__).with_name("PROTOCOL.md")
SPEC = SPEC_PATH.read_text(encoding="utf-8")
VECTOR_RE = re.compile(
    r"#### Vector (\d+): (\w+) \((\d+) bytes\)\s+```json\n(.*?)\n```\s+```hex\n(.*?)\n```",
    re.DOTALL,
)
VECTORS = [
    (int(n), name, int(size), json.loads(body), bytes.fromhex("".join(hexed.split())))
    for n, name, size, body, hexed in VECTOR_RE.findall(SPEC)
]


def test_spec_holds_vectors_for_every_message_type():
    assert {name for _, name, _, _, _ in VECTORS} == set(p.MESSAGE_CLASSES)


def test_vector_section_is_what_the_generator_prints():
    section = SPEC[SPEC.index(BEGIN_MARKER) : SPEC.index(END_MARKER) + len(END_MARKER)]
    assert section == render_markdown(), "run: python -m protocol.vectors --write " + str(SPEC_PATH)


@pytest.mark.parametrize(
    ("number", "name", "size", "as_json", "frame"),
    VECTORS,
    ids=[f"{n}-{name}" for n, name, *_ in VECTORS],
)
def test_vector_decodes_to_its_map_and_encodes_to_its_bytes(number, name, size, as_json, frame):
    assert len(frame) == size
    decoder = p.FrameDecoder()
    decoder.feed(frame)
    message = decoder.next_message()
    assert message is not None and message.type == name
    assert message.model_dump(exclude_none=True) == as_json
    rebuilt = p.MESSAGE_CLASSES[name].model_validate(as_json)
    assert p.encode_frame(rebuilt) == frame


def test_spec_error_table_lists_exactly_the_codec_error_codes():
    section = SPEC[SPEC.index("## 7. Errors") : SPEC.index("## 8.")]
    listed = set(re.findall(r"^\| `(\w+)` \| (?:yes|no)", section, re.MULTILINE))
    assert listed == {cls.code for cls in p.ALL_ERROR_CLASSES}


def test_spec_error_section_lists_exactly_the_daemons_refusal_codes():
    from racbotd.daemon.core import DAEMON_REFUSAL_CODES
    from racbotd.motion import REFUSAL_CODES

    section = SPEC[SPEC.index("## 7. Errors") : SPEC.index("## 8.")]
    daemon_table = section[section.index("of its own") :]
    listed = set(re.findall(r"^\| `(\w+)` \| (?!yes|no)", daemon_table, re.MULTILINE))
    assert listed == set(REFUSAL_CODES) | set(DAEMON_REFUSAL_CODES)


def test_spec_message_tables_name_every_field_of_every_message():
    section = SPEC[SPEC.index("## 4. Messages") : SPEC.index("## 5.")]
    for name, cls in p.MESSAGE_CLASSES.items():
        assert f"`{name}`" in section, name
        for field in cls.model_fields:
            if field != "type":
                assert f"`{field}`" in section, f"{name}.{field} is not documented"


def test_spec_handshake_section_names_every_session_error_code():
    section = SPEC[SPEC.index("## 6. Handshake") : SPEC.index("## 7.")]
    for code in p.SESSION_ERROR_CODES:
        assert f"`{code}`" in section, code
