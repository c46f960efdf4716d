"""adele.numfmt gives exactly the built-in's rounding of a float."""

import random

from adele.numfmt import decimals, nearest_int


def test_nearest_int_and_decimals_match_the_builtin():
    rng = random.Random(0)
    xs = [0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 0.49999999999999994, 1e15 + 0.5, 3.0, -3.0]
    xs += [rng.uniform(-1e4, 1e4) * rng.choice([1e-3, 1.0, 1e3]) for _ in range(20000)]
    xs += [rng.randint(-1000, 1000) + 0.5 for _ in range(2000)]
    for x in xs:
        assert nearest_int(x) == round(x), x
        assert isinstance(nearest_int(x), int)
        for n in (0, 2, 3, 4):
            assert decimals(x, n) == round(x, n), (x, n)
