"""CLI fuzz: hundreds of seeded random mutations of the shipped robot config and scenarios, each
run through ``tdarc-hil run`` as a user would. Every one must either be valid (the daemon runs,
DISARMED, and stops) or be refused in one line with exit status 2: never a traceback, never a
hang, and never armed (no ``arm`` is ever given)."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from tdarc_hil.base.resources import config_path
from tdarc_hil.cli.main import main

CCUB = config_path("ccub.toml").read_bytes()
SCENARIOS = [config_path(f"scenarios/{n}.toml").read_bytes() for n in ("s1-slow", "s1-fast",
                                                                         "s2")]
#: Values a user (or an attacker) might put anywhere.
VALUES = [b"-1", b"0", b"1", b"1e300", b"-1e300", b"nan", b"inf", b"-inf", b"1e-12", b'"x"',
          b'""', b"true", b"[]", b"[1, 2, 3, 4, 5, 6, 7]", b"{}", b'"../../x"', b'"r_knee_x"',
          b'"l_knee"', b'"can0 "', b'"le/ft"', b'"\\u3000"', b"0x7f", b"1_000_000_000",
          b"2026-01-01", b'"' + b"c" * 120 + b'"', b"[0.1, 0.2, 0.3]", b"9" * 400]
CHUNKS, PER_CHUNK = 8, 100  # 800 mutations, half configs, half scenarios


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One to three random edits of a TOML file's bytes."""
    lines = data.split(b"\n")
    for _ in range(rng.randint(1, 3)):
        i = rng.randrange(len(lines))
        op = rng.randrange(8)
        line = lines[i]
        if op == 0:
            del lines[i]
        elif op == 1:
            lines.insert(i, line)
        elif op == 2 and b"=" in line:  # a new value
            key = line.split(b"=", 1)[0]
            lines[i] = key + b"= " + rng.choice(VALUES)
        elif op == 3 and b"=" in line:  # a misspelt key
            key, value = line.split(b"=", 1)
            k = bytearray(key.strip())
            if k:
                k[rng.randrange(len(k))] = rng.choice(b"abcxyz_")
            lines[i] = bytes(k) + b" =" + value
        elif op == 4:  # random bytes
            pos = rng.randrange(len(line) + 1)
            lines[i] = line[:pos] + rng.randbytes(rng.randint(1, 6)) + line[pos:]
        elif op == 5:  # cut the file here
            lines = lines[: i + 1]
            lines[-1] = line[: rng.randrange(len(line) + 1)]
            break
        elif op == 6 and line.startswith(b"["):  # another table header
            lines[i] = rng.choice([b"[robot]", b"[[legs]]", b"[[legs.joints]]", b"[x]",
                                   b"[[phases]]", b"[[faults]]", b"[trajectory]"])
        else:  # a number nudged
            lines[i] = line.replace(b"0.", b"-0.", 1).replace(b"= 1", b"= 100", 1)
    return b"\n".join(lines)


@pytest.mark.parametrize("chunk", range(CHUNKS))
def test_mutated_inputs_run_or_are_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], chunk: int,
) -> None:
    rng = random.Random(1000 + chunk)
    outcomes = {"valid": 0, "refused": 0}
    for k in range(PER_CHUNK):
        robot, scenario = tmp_path / f"r{k}.toml", tmp_path / f"s{k}.toml"
        fuzz_config = k % 2 == 0
        robot.write_bytes(mutate(CCUB, rng) if fuzz_config else CCUB)
        base = SCENARIOS[rng.randrange(len(SCENARIOS))]
        scenario.write_bytes(base if fuzz_config else mutate(base, rng))
        argv = ["run", "--interface", "virtual", "--channel", f"fz{chunk}-{k}a,fz{chunk}-{k}b",
                "--config", str(robot), "--scenario", str(scenario), "--seconds", "0.005",
                "--no-control-socket", "--summary", str(tmp_path / f"sum{k}.json")]
        rc = main(argv)  # a traceback would fail the test here
        err = capsys.readouterr().err
        errors = [line for line in err.splitlines() if "error" in line]
        if rc == 2:
            outcomes["refused"] += 1
            assert len(errors) == 1 and errors[0].startswith("tdarc-hil: error: "), err
            assert "Traceback" not in err
            assert not (tmp_path / f"sum{k}.json").exists()  # nothing was started
        else:
            outcomes["valid"] += 1
            assert rc == 0, (rc, err)
            summary = (tmp_path / f"sum{k}.json").read_text()
            assert '"ARMED"' not in summary and '"RUNNING"' not in summary
    assert outcomes["refused"] > PER_CHUNK // 4  # the mutations do reach the checks
    print(f"chunk {chunk}: {outcomes}")  # noqa: T201 - the counts, with -s
