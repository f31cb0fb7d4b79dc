"""A tiny, fast scenario file for the scenario tests: tests/tools/test_scenario.py runs it,
tests/tools/test_scenario_file.py edits it key by key into malformed ones."""

TINY = """
name = "tiny"
system = "dual_ur5_omni"
base = "fixed"
dt = 0.01
duration = 0.5

[relative]
[[relative.segments]]
type = "line"
start = 0.0
end = 0.5
to = [0.0, 0.02, 0.0]

[reference]
[[reference.segments]]
type = "hold"
start = 0.0
end = 0.5

[[spin]]
joint = "A.joint6"
rev_s = 0.25
start = 0.1
end = 0.4
"""


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p
