"""The throughput benchmark's precision rule: a 16-bit planner is kept where it judges as the search's float32 does."""

from benchmarks.search_throughput import CONTROL, differing, keeps_verdicts


def test_a_reduced_precision_is_read_against_float32s_own_rounding():
    exact = [True] * 8 + [False] * 2
    flip = lambda v, *i: [not x if k in i else x for k, x in enumerate(v)]  # noqa: E731
    # GPU: TF32 float32 flips 2 near-boundary episodes of the exact verdicts; float16 flips 2 others (as far off),
    # bfloat16 flips 3 (further off)
    gpu = {CONTROL: exact, "float32": flip(exact, 7, 8), "float16": flip(exact, 6, 9), "bfloat16": flip(exact, 5, 6, 9)}
    assert differing(gpu, CONTROL) == {CONTROL: 0, "float32": 2, "float16": 2, "bfloat16": 3}
    assert differing(gpu, "float32")["float16"] == 4  # identical-to-float32 would have refused it
    assert keeps_verdicts({k: gpu[k] for k in (CONTROL, "float32", "float16")})
    assert not keeps_verdicts(gpu)
    # CPU: the control is float32's own arithmetic, so a kept precision must give identical verdicts
    cpu = {CONTROL: exact, "float32": exact, "bfloat16": exact}
    assert keeps_verdicts(cpu) and not keeps_verdicts({**cpu, "bfloat16": flip(exact, 0)})
