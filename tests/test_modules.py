"""How the package is put together: no import cycles, parallel a leaf, one canvas for all
pattern additions."""

import ast
from pathlib import Path

import numpy as np
import pytest

import lfmloc
from lfmloc import forward, parallel
from lfmloc.forward import Canvas

ROOT = Path(lfmloc.__file__).parent


def _module_imports() -> dict[str, set[str]]:
    """Module-level lfmloc imports of every lfmloc module (``a.b`` names, packages included)."""
    mods = {}
    for f in ROOT.rglob("*.py"):
        parts = f.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = f
    graph = {}
    for name, f in mods.items():
        here = name.split(".") if f.name == "__init__.py" else name.split(".")[:-1]
        deps = set()
        for node in ast.parse(f.read_text()).body:
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("lfmloc")}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here[: len(here) - node.level + 1]
                    m = ".".join(base + ([node.module] if node.module else []))
                else:
                    m = node.module or ""
                if m.startswith("lfmloc"):
                    for a in node.names:
                        deps.add(f"{m}.{a.name}" if f"{m}.{a.name}" in mods else m)
        graph[name] = {d for d in deps if d in mods and d != name}
    return graph


def test_no_import_cycles_and_parallel_is_a_leaf():
    graph = _module_imports()
    assert graph["lfmloc.parallel"] <= {"lfmloc.errors"}
    assert "lfmloc.forward.psf" not in graph and "lfmloc._threads" not in graph
    done, on_path = set(), []

    def visit(n):
        on_path.append(n)
        for d in graph[n]:
            assert d not in on_path, f"import cycle: {' -> '.join(on_path[on_path.index(d) :])}"
            if d not in done:
                visit(d)
        on_path.pop()
        done.add(n)

    for n in sorted(graph):
        if n not in done:
            visit(n)


def test_fft_workers_are_shared_while_threads_run():
    seen = parallel.run(lambda: parallel.fft_workers(), [()] * 2, 2)
    assert all(s >= 1 for s in seen)  # each FFT its share of the cores, not all (-1)
    assert parallel.fft_workers() == -1


@pytest.fixture(scope="module")
def stack(scope):
    return forward.pattern_stack(scope, np.array([-2.0, 0.0]), 3, cache=False)


def test_moved_patterns_equal_clipped_additions(stack):
    q, r = stack.samples_per_lenslet, int(stack.radius_lenslets.max())
    big = r + 2
    rng = np.random.default_rng(3)
    entries = [
        ((int(a), int(b), int(k), int(l)), float(v))
        for a, b, k, l, v in zip(
            rng.integers(0, 3, 12),
            rng.integers(0, 3, 12),
            rng.integers(-2, 3, 12),
            rng.integers(-2, 3, 12),
            rng.uniform(0.1, 2.0, 12),
            strict=True,
        )
    ]
    for m in range(2):
        fused = Canvas((2 * big + 1, 2 * big + 1), q, (-big, -big))
        fused.add_moved(stack, m, entries, 2)
        plain = Canvas((2 * big + 1, 2 * big + 1), q, (-big, -big))
        plain.add(stack, [forward.BallWeight(m, a, b, k, l, v) for (a, b, k, l), v in entries])
        assert np.abs(plain.image).max() > 0
        np.testing.assert_allclose(
            fused.image, plain.image, rtol=1e-5, atol=1e-6 * plain.image.max()
        )
        # the guard rows take what wraps: nothing leaks past the image
        assert fused._buf[: fused.cols].max() == 0 and fused._buf[-fused.cols :].max() == 0
        with pytest.raises(ValueError, match="outside"):
            fused.add_moved(stack, m, entries, big)


def test_canvas_origin_places_patterns_in_the_frame(stack):
    q = stack.samples_per_lenslet
    r = int(stack.radius_lenslets[1])
    w = [forward.BallWeight(1, 1, 1, 5, -3, 1.0)]
    inside = Canvas((2 * r + 1, 2 * r + 1), q, (5 - r, -3 - r), np.float64)
    inside.add(stack, w)
    assert np.array_equal(inside.image, stack.pattern(1, 1, 1))
    shifted = Canvas((2 * r + 1, 2 * r + 1), q, (5 - r + 1, -3 - r), np.float64)
    shifted.add(stack, w)  # one lenslet row further down: the top row is clipped away
    assert np.array_equal(shifted.image[:-q], stack.pattern(1, 1, 1)[q:])
    assert not shifted.image[-q:].any()
