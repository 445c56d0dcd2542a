"""docs/wire-format.md: its numpy-and-zenoh example, run as printed against
`htd up sim-lockstep`, receives and decodes the sim's joint states; its hash statements
hold. Cross-process: the only test of a plain zenoh session (no htd code) on the bus."""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys

import pytest

from common import messages as m
from common.bus import DEFAULT_RENDEZVOUS
from common.mcap_format import schema_json
from tests.conftest import ROOT, htd_cmd

DOC = ROOT / "docs" / "wire-format.md"


def doc_example() -> str:
    """The python block of the section 'Decoding with numpy alone'."""
    text = DOC.read_text()
    section = text.split("## Decoding with numpy alone", 1)[1].split("\n## ", 1)[0]
    (code,) = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    return code


def test_the_documented_hash_and_schema_record() -> None:
    text = DOC.read_text()
    digest = hashlib.blake2b(m.JointState.SCHEMA.encode(), digest_size=8).digest()
    h = m.JointState.SCHEMA_HASH
    assert f"{h:016x}" == digest[::-1].hex() and f"`{h:016x}`" in text
    assert f"`{digest.hex()}`" in text and m.JointState().encode()[8:16] == digest
    for schema in (m.BodyCommand.SCHEMA, m.JointState.SCHEMA, m.Image.SCHEMA):
        assert f"    {schema}\n" in text
    record = schema_json(m.Image)
    for key in record:
        assert f"| `{key}` |" in text, f"schema record key {key!r} is not documented"
    assert record["symbols"] == ["H", "W"]
    assert record["schema_hash"] == f"{m.Image.SCHEMA_HASH:016x}"
    assert f'"fields": {json.dumps(record["header"]["fields"])}' in text
    assert [sorted(f) for f in record["fields"]] == [["doc", "dtype", "name", "shape"]]


def test_the_documented_example_receives_from_htd_up_sim_lockstep(procs, rendezvous) -> None:
    code = doc_example()
    assert code.count(DEFAULT_RENDEZVOUS) == 1, "the example connects to the default rendezvous"
    code = code.replace(DEFAULT_RENDEZVOUS, rendezvous)  # a port of this test's own
    sup = subprocess.Popen(
        htd_cmd("up", "sim-lockstep", "--set", f"bus.rendezvous={rendezvous}"),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    procs.append(sup)
    try:
        r = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT
        )
    except subprocess.TimeoutExpired:
        pytest.fail("the documented example received nothing within 120 s")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 5, r.stdout
    seqs, stamps = [], []
    for line in lines:
        got = re.fullmatch(r"([0-9a-f]{16}) seq (\d+) sim (\d+\.\d{3}) s q\[:3\] \[.*\]", line)
        assert got is not None, line
        assert got[1] == f"{m.JointState.SCHEMA_HASH:016x}"
        seqs.append(int(got[2]))
        stamps.append(float(got[3]))
    assert seqs == sorted(seqs) and len(set(seqs)) == 5
    assert stamps == sorted(stamps) and all(round(t * 1000) % 20 == 0 for t in stamps)
    sup.terminate()
    assert sup.wait(timeout=30) == 0
