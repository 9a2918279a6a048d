"""Property-based: any YAML overlay is either accepted or refused with exit 2 and one line naming the file and
the key; never a traceback (``slot-companion check-config``, in process)."""

from __future__ import annotations

import contextlib
import io
import tempfile
from pathlib import Path

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slot_companion.cli import main
from slot_companion.config import load_config

DEFAULTS = load_config().model_dump()
GROUPS = sorted(DEFAULTS)
KEYS = sorted({(g, k) for g in GROUPS if isinstance(DEFAULTS[g], dict) for k in DEFAULTS[g]})

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
)  # fmt: skip
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6),
                                                                                          inner, max_size=3),
                      max_leaves=8)  # fmt: skip
known_key = st.sampled_from(KEYS)
any_key = st.one_of(known_key, st.tuples(st.sampled_from(GROUPS), st.text(min_size=1, max_size=8)),
                    st.tuples(st.text(min_size=1, max_size=8), st.text(min_size=1, max_size=8)))  # fmt: skip
overlays = st.lists(st.tuples(any_key, values), min_size=1, max_size=4)


def _check(text: str) -> tuple[int, str]:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "overlay.yaml"
        path.write_text(text)
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(["check-config", str(path)])
        return rc, err.getvalue()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(overlays)
def test_generated_overlays_are_accepted_or_refused_with_the_key_named(entries):
    doc: dict = {}
    for (group, key), value in entries:
        doc.setdefault(group, {})[key] = value
    text = yaml.safe_dump(doc, allow_unicode=True)
    rc, err = _check(text)
    assert rc in (0, 2), (rc, err)
    if rc == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and "overlay.yaml" in lines[0], err
        assert "Traceback" not in err
        named = any(g in lines[0] or repr(g)[1:-1] in lines[0] for g in doc)  # a group name, escaped if need be
        assert named or "line" in lines[0], err  # the key path (or the YAML line) is named
    else:
        assert err == ""


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.text(max_size=200))
def test_arbitrary_text_is_accepted_or_refused_in_one_line(text):
    rc, err = _check(text)
    assert rc in (0, 2) and "Traceback" not in err
    if rc == 2:
        assert len(err.strip().splitlines()) == 1 and "overlay.yaml" in err
