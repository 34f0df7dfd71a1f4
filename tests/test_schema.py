"""``piezoctl schema``: the JSON Schema agrees with the loader on real and broken configs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.config import load_config_text
from piezoctl.config.yamlio import NumberLoader
from piezoctl.errors import ConfigError

jsonschema = pytest.importorskip("jsonschema")

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))


@pytest.fixture(scope="module")
def validator():
    result = CliRunner().invoke(app, ["schema"])
    assert result.exit_code == 0, result.output
    schema = json.loads(result.output)
    jsonschema.Draft202012Validator.check_schema(schema)  # a valid schema document
    return jsonschema.Draft202012Validator(schema)


def errors(validator, text: str) -> list[str]:
    # Read as an editor's YAML 1.2 server does: 5.19e5 is a number (piezoctl's NumberLoader).
    def flat(error):
        yield error.message
        for sub in error.context or ():
            yield from flat(sub)

    return [m for e in validator.iter_errors(yaml.load(text, Loader=NumberLoader)) for m in flat(e)]


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_schema_validates_every_shipped_config(validator, path):
    assert errors(validator, path.read_text(encoding="utf-8")) == []


@pytest.mark.parametrize("text, why", [
    ("stage:\n  sede: 1\n", "'sede' was unexpected"),
    ("refrence: {trip_um: 90}\n", "'refrence' was unexpected"),
    ("gains:\n  emk: {lambda: 90, alpha: 4130, k1: 530}\n", "'k1' was unexpected"),
    ("gains:\n  lqr: {lambda: 1}\n", "'lqr' was unexpected"),
])
def test_schema_rejects_an_unknown_key_as_the_loader_does(validator, text, why):
    assert any(why in e for e in errors(validator, text))
    with pytest.raises(ConfigError, match="unknown"):
        load_config_text(text)


@pytest.mark.parametrize("text", [
    "dt_s: 0.5\n", "dt_s: 1e-12\n", "stage: {adc_bits: 4}\n", "stage: {seed: -1}\n",
    "gains: {observer: {lambda: 90, alpha: 4130}}\n", "reference: {shape: square}\n",
    "model: {a1: 1.65e3}\n", "calibration: {include_drift: 1}\n", "reference: {omega_rad_s: []}\n",
])
def test_schema_and_loader_refuse_the_same_values(validator, text):
    assert errors(validator, text), text
    with pytest.raises(ConfigError):
        load_config_text(text)


@pytest.mark.parametrize("text", [
    "gains: {proposed: gains/table1-proposed.yaml}\n", "stage: {adc_bits: 0}\n",
    "reference: {omega_rad_s: 20}\n", "stage: {hysteresis: {operators: 12.0}}\n",
])
def test_schema_accepts_what_the_loader_accepts(validator, text):
    assert errors(validator, text) == []
    load_config_text(text, base_dir=ROOT / "configs")


def test_schema_fields_carry_their_documentation(validator):
    props = validator.schema["$defs"]["ProposedGains"]["properties"]
    assert "Learning gain of eq 34" in props["kp"]["description"]
    assert props["lambda"]["exclusiveMinimum"] == 0.0


def test_schema_out_writes_a_file(tmp_path):
    out = tmp_path / "piezoctl.schema.json"
    result = CliRunner().invoke(app, ["schema", "--out", str(out)])
    assert result.exit_code == 0 and "wrote" in result.output
    assert json.loads(out.read_text())["title"] == "piezoctl config"
    bad = CliRunner().invoke(app, ["schema", "--out", str(tmp_path / "none" / "x.json")])
    assert bad.exit_code == 2 and "cannot write" in bad.output


def _lsp_diagnostics(server: str, doc: Path, timeout_s: float = 60.0) -> list[str]:
    """Open ``doc`` in a yaml-language-server over stdio; the diagnostics it publishes, as 'line N: message'."""
    import subprocess
    import time

    p = subprocess.Popen(["node", server, "--stdio"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL)

    def send(msg):
        body = json.dumps(msg).encode()
        p.stdin.write(f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
        p.stdin.flush()

    def read():
        headers = {}
        while line := p.stdout.readline().decode().strip():
            key, value = line.split(": ", 1)
            headers[key] = value
        return json.loads(p.stdout.read(int(headers["Content-Length"])))

    try:
        send({"jsonrpc": "2.0", "id": 1, "method": "initialize",
              "params": {"processId": None, "rootUri": doc.parent.as_uri(), "capabilities": {}}})
        while read().get("id") != 1:
            pass
        send({"jsonrpc": "2.0", "method": "initialized", "params": {}})
        send({"jsonrpc": "2.0", "method": "textDocument/didOpen", "params": {"textDocument": {
            "uri": doc.as_uri(), "languageId": "yaml", "version": 1, "text": doc.read_text()}}})
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:  # a bound on a hung server, not a timing assertion
            msg = read()
            if "method" in msg and msg.get("id") is not None:  # a request to us (configuration, ...)
                send({"jsonrpc": "2.0", "id": msg["id"], "result": [{"validate": True}] * 8})
            if msg.get("method") == "textDocument/publishDiagnostics" and msg["params"]["diagnostics"]:
                return [f"line {d['range']['start']['line'] + 1}: {d['message']}" for d in msg["params"]["diagnostics"]]
        return []
    finally:
        p.kill()
        p.wait()


def test_a_yaml_language_server_fed_the_schema_reports_an_unknown_key(tmp_path):
    """Runs where $PIEZOCTL_YAML_LS names yaml-language-server's bin script (npm i yaml-language-server)."""
    import os
    import shutil

    server = os.environ.get("PIEZOCTL_YAML_LS")
    if not server or not shutil.which("node"):
        pytest.skip("set PIEZOCTL_YAML_LS to node_modules/yaml-language-server/bin/yaml-language-server")
    schema = tmp_path / "piezoctl.schema.json"
    assert CliRunner().invoke(app, ["schema", "--out", str(schema)]).exit_code == 0
    doc = tmp_path / "test.yaml"
    doc.write_text(f"# yaml-language-server: $schema={schema}\ndt_s: 1.0e-4\nstage:\n  sede: 3\n  noise_v: 2\n")
    found = _lsp_diagnostics(server, doc)
    assert "line 4: Property sede is not allowed." in found
    assert any(d.startswith("line 5:") and "maximum" in d for d in found)
