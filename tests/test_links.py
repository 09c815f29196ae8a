"""Statistical tests of the netem-like link model (zformation.net.links) and parsing tests
of its settings (zformation.config.links).

Tolerances: every statistical check allows 5 standard errors of the estimate for the sample
size used (a false failure has probability < 1e-6 per check); where draws are correlated the
standard error includes the variance inflation of the process, derived next to each check.
All seeds are fixed, so the tests are deterministic anyway.
"""

import json
import math

import numpy as np
import pytest
from scipy.stats import norm

from zformation.config.links import (
    LinkParams,
    LinksConfig,
    apply_change,
    link_params_to_dict,
    parse_links,
)
from zformation.config.units import parse_duration, parse_length, parse_probability
from zformation.errors import ConfigError
from zformation.net.links import Link, LinkQueue

Z = 5.0  # standard errors allowed


def make_link(table: dict, seed: int = 0) -> Link:
    params = parse_links(table).default
    return Link(params, lambda: np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0]))


def offer_many(link: Link, n: int, interval: float = 1e-3, payload: bytes = b"msg"):
    """The deliveries of n messages offered every `interval` seconds."""
    return [link.offer(payload, k * interval) for k in range(n)]


def single_delays(link: Link, n: int) -> np.ndarray:
    """Delays of n messages offered at t = 0 on a link that neither loses nor duplicates."""
    return np.array([link.offer(b"x", 0.0)[0][0] for _ in range(n)])


def binomial_tolerance(p: float, n: int, inflation: float = 1.0) -> float:
    return Z * math.sqrt(p * (1.0 - p) * inflation / n)


def lag1_autocorrelation(x: np.ndarray) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-1], x[1:]) / np.dot(x, x))


def markov_mean_se(transition: np.ndarray, g: np.ndarray, n: int) -> tuple[float, float]:
    """Stationary mean of Bernoulli(g(state)) outcomes of a Markov chain, and the standard
    error of its n-sample average: the chain's asymptotic variance of g (through the
    fundamental matrix Z = (I - P + 1 pi)^-1) plus the Bernoulli noise E[g (1 - g)]."""
    size = len(transition)
    eigenvalues, eigenvectors = np.linalg.eig(transition.T)
    pi = np.real(eigenvectors[:, np.argmin(abs(eigenvalues - 1.0))])
    pi /= pi.sum()
    centred = g - pi @ g
    fundamental = np.linalg.inv(np.eye(size) - transition + np.outer(np.ones(size), pi))
    chain_variance = 2.0 * pi @ (centred * (fundamental @ centred)) - pi @ centred**2
    noise_variance = pi @ (g * (1.0 - g))
    return float(pi @ g), math.sqrt((chain_variance + noise_variance) / n)


def lost(deliveries: list) -> np.ndarray:
    return np.array([len(d) == 0 for d in deliveries])


# --- loss ----------------------------------------------------------------------------------


def test_random_loss_rate():
    n, p = 20_000, 0.2
    link = make_link({"loss": p})
    rate = lost(offer_many(link, n)).mean()
    assert abs(rate - p) < binomial_tolerance(p, n)
    assert link.dropped == round(rate * n) and link.received == n


def test_correlated_random_loss_keeps_the_rate_and_adds_memory():
    n, p, rho = 40_000, 0.2, 0.5
    losses = lost(offer_many(make_link({"loss": p, "loss_correlation": rho}), n))
    # Indicators of a Gaussian AR(1) (coefficient a) have lag-k correlation <= a^k, so the
    # variance of their mean is inflated by at most (1 + a) / (1 - a).
    a = 2.0 * math.sin(math.pi * rho / 6.0)
    assert abs(losses.mean() - p) < binomial_tolerance(p, n, (1 + a) / (1 - a))
    after_loss = losses[1:][losses[:-1]].mean()
    assert after_loss > p + 0.1  # bursts: a loss makes the next one more likely


@pytest.mark.parametrize(
    ("ge", "loss_bad", "loss_good"),
    [
        ({"ge_p": 0.05, "ge_r": 0.3}, 1.0, 0.0),  # simple Gilbert (1-h = 1, 1-k = 0)
        ({"ge_p": 0.1}, 1.0, 0.0),  # tc defaults: r = 1 - p, i.e. Bernoulli(p)
        ({"ge_p": 0.05, "ge_r": 0.2, "ge_1_h": 0.6, "ge_1_k": 0.02}, 0.6, 0.02),
    ],
)
def test_gilbert_elliott_loss_rate(ge, loss_bad, loss_good):
    n = 100_000
    params = parse_links({"loss_model": "gemodel", **ge}).default
    p, r = params.ge_p, params.ge_r_value
    transition = np.array([[1 - p, p], [r, 1 - r]])  # states good, bad
    expected, se = markov_mean_se(transition, np.array([loss_good, loss_bad]), n)
    rate = lost(offer_many(make_link({"loss_model": "gemodel", **ge}), n)).mean()
    assert abs(rate - expected) < Z * se


def test_gilbert_elliott_burst_length_is_one_over_r():
    n, p, r = 100_000, 0.05, 0.3
    losses = lost(offer_many(make_link({"loss_model": "gemodel", "ge_p": p, "ge_r": r}), n))
    assert abs(losses.mean() - p / (p + r)) < 0.02  # checked precisely above
    edges = np.diff(np.concatenate(([0], losses.astype(int), [0])))
    bursts = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    # Bursts are geometric(r): mean 1/r, std sqrt(1 - r)/r, about n p r / (p + r) of them.
    se = math.sqrt(1 - r) / r / math.sqrt(len(bursts))
    assert abs(bursts.mean() - 1 / r) < Z * se


def test_four_state_loss_rate_matches_the_stationary_distribution():
    n = 100_000
    p13, p31, p32, p23, p14 = 0.05, 0.4, 0.3, 0.2, 0.02
    table = {"loss_model": "state", "state_p13": p13, "state_p31": p31, "state_p32": p32}
    table |= {"state_p23": p23, "state_p14": p14}
    transition = np.array(
        [
            [1 - p13 - p14, 0, p13, p14],
            [0, 1 - p23, p23, 0],
            [p31, p32, 1 - p31 - p32, 0],
            [1, 0, 0, 0],
        ]
    )
    expected, se = markov_mean_se(transition, np.array([0.0, 0.0, 1.0, 1.0]), n)
    rate = lost(offer_many(make_link(table), n)).mean()
    assert abs(rate - expected) < Z * se


def test_four_state_defaults_follow_tc():
    params = parse_links({"loss_model": "state", "state_p13": "10%"}).default
    assert params.state_p31_value == pytest.approx(0.9)
    assert (params.state_p32, params.state_p23, params.state_p14) == (0.0, 1.0, 0.0)


# --- delay ---------------------------------------------------------------------------------

T_MAX = 32767 / 8192  # netem's s16 tables, scaled by NETEM_DIST_SCALE


def netem_table_value(distribution: str, u: np.ndarray) -> np.ndarray:
    """netem's distribution tables as iproute2's netem/{normal,pareto,paretonormal}.c build
    them (inverse CDFs in units of jitter), written independently of the module."""
    normal = np.clip(norm.ppf(u), -4.0, T_MAX)
    pareto = np.minimum(((1.0 - u) ** (-1 / 3) - 1.5) * 4 / 3, T_MAX)
    return {
        "uniform": 2 * u - 1,
        "normal": normal,
        "pareto": pareto,
        "paretonormal": (normal + 3 * pareto) / 4,
    }[distribution]


@pytest.mark.parametrize("distribution", ["uniform", "normal", "pareto", "paretonormal"])
def test_delay_mean_spread_and_bounds(distribution):
    n, delay, jitter = 20_000, 0.1, 0.02
    link = make_link({"delay": "100ms", "jitter": "20ms", "distribution": distribution})
    delays = single_delays(link, n)
    grid = netem_table_value(distribution, (np.arange(1_000_000) + 0.5) / 1_000_000)
    mean = delay + jitter * grid.mean()
    std = jitter * grid.std()
    kurtosis = np.mean((grid - grid.mean()) ** 4) / grid.var() ** 2
    # SE of a mean: std/sqrt(n); of a standard deviation: std sqrt((kurtosis - 1) / (4 n)).
    assert abs(delays.mean() - mean) < Z * std / math.sqrt(n)
    assert abs(delays.std() - std) < Z * std * math.sqrt((kurtosis - 1) / (4 * n))
    assert delays.min() >= delay + jitter * grid.min() - 1e-12
    assert delays.max() <= delay + jitter * T_MAX + 1e-12
    expected = {
        "uniform": (delay, jitter / math.sqrt(3), delay - jitter),
        "normal": (delay, jitter, delay - 4 * jitter),
        "pareto": (delay - 0.033 * jitter, 0.821 * jitter, delay - 2 / 3 * jitter),
        "paretonormal": (delay - 0.025 * jitter, 0.835 * jitter, delay - 1.5 * jitter),
    }[distribution]
    assert mean == pytest.approx(expected[0], abs=0.001 * jitter)
    assert std == pytest.approx(expected[1], rel=0.01)
    assert delays.min() >= expected[2] - 1e-12


def test_pareto_has_netems_heavy_right_tail():
    delays = single_delays(
        make_link({"delay": 0.1, "jitter": 0.02, "distribution": "pareto"}), 20_000
    )
    median = np.median(delays)
    assert delays.max() - median > 3 * (median - delays.min())


def test_negative_delays_are_sent_at_once():
    link = make_link({"delay": "1ms", "jitter": "10ms"})
    assert single_delays(link, 1000).min() == 0.0


@pytest.mark.parametrize(("distribution", "expected"), [("uniform", 0.5), ("normal", 0.5176)])
def test_delay_correlation_sets_the_lag1_autocorrelation(distribution, expected):
    n, rho, jitter = 20_000, 0.5, 0.02
    table = {"delay": 0.1, "jitter": jitter, "delay_correlation": rho}
    delays = single_delays(make_link(table | {"distribution": distribution}), n)
    # Bartlett: SE of a lag-1 autocorrelation is about sqrt((1 - rho^2) / n). For normal the
    # Gaussian coefficient 2 sin(pi rho / 6) = 0.5176 shows through: "roughly rho".
    assert abs(lag1_autocorrelation(delays) - expected) < Z * math.sqrt((1 - rho**2) / n)
    if distribution == "uniform":  # correlation leaves the spread as configured; variance of
        # the estimate inflated by at most (1 + rho) / (1 - rho) = 3, kurtosis 1.8
        std = jitter / math.sqrt(3)
        assert abs(delays.std() - std) < Z * std * math.sqrt(3 * 0.8 / (4 * n))


# --- duplication, reordering, corruption, range -------------------------------------------


def test_duplication_fraction():
    n, p = 20_000, 0.1
    link = make_link({"duplicate": "10%", "delay": "10ms", "jitter": "5ms"})
    deliveries = offer_many(link, n)
    doubled = [d for d in deliveries if len(d) == 2]
    assert all(len(d) in (1, 2) for d in deliveries)
    assert abs(len(doubled) / n - p) < binomial_tolerance(p, n)
    assert link.duplicated == len(doubled)
    assert all(a[1] == b[1] == b"msg" for a, b in doubled)
    assert sum(a[0] != b[0] for a, b in doubled) > 0.99 * len(doubled)  # own delays


def test_duplicate_then_loss_counts_copies_like_netem():
    # netem: copies = 1 + duplicated - lost; the clone then meets the loss model again.
    # With duplicate = 1 and loss p: two copies with (1 - p)^2, one otherwise, never none.
    n, p = 20_000, 0.3
    copies = np.array([len(d) for d in offer_many(make_link({"duplicate": 1.0, "loss": p}), n)])
    assert copies.min() == 1
    assert abs((copies == 2).mean() - (1 - p) ** 2) < binomial_tolerance((1 - p) ** 2, n)


def delivery_order(deliveries: list) -> list[int]:
    """Offer indexes in the order a LinkQueue releases them."""
    queue: LinkQueue[int] = LinkQueue()
    for index, copies in enumerate(deliveries):
        for at, _ in copies:
            queue.push(at, index, index)
    return queue.pop_due(math.inf)


def overtaking_fraction(order: list[int]) -> float:
    """Fraction of messages delivered before some message that was offered earlier."""
    later_min = np.minimum.accumulate(np.array(order[::-1]))[::-1]
    overtook = [later_min[i + 1] < order[i] for i in range(len(order) - 1)]
    return sum(overtook) / len(order)


def test_reorder_option_sends_a_fraction_at_once():
    n, p = 20_000, 0.25
    link = make_link({"delay": "10ms", "reorder": "25%"})  # messages every 1 ms
    deliveries = offer_many(link, n)
    immediate = [d[0][0] == k * 1e-3 for k, d in enumerate(deliveries)]
    assert sum(immediate) == link.reordered
    assert abs(link.reordered / n - p) < binomial_tolerance(p, n)
    # A message sent at once overtakes the ~9 delayed ones in flight (unless all of them
    # were sent at once too: probability 0.25^9, negligible).
    assert abs(overtaking_fraction(delivery_order(deliveries)) - p) < binomial_tolerance(p, n)


def test_reorder_gap_reorders_every_gth_message():
    link = make_link({"delay": "10ms", "reorder": 1.0, "reorder_gap": 5})
    deliveries = offer_many(link, 100)
    immediate = [k for k, d in enumerate(deliveries) if d[0][0] == k * 1e-3]
    assert immediate == list(range(4, 100, 5))


def test_large_jitter_reorders_without_fifo():
    n, delay, jitter, interval = 20_000, 0.05, 0.05, 0.01
    link = make_link({"delay": delay, "jitter": jitter})
    deliveries = offer_many(link, n, interval)
    times = np.array([d[0][0] for d in deliveries])
    # Uniform delays on [0, 2J]: the difference of two is triangular on [-2J, 2J], so
    # P(message k arrives before k-1) = (2J - interval)^2 / (2 (2J)^2) = 0.405. These
    # indicators are 1-dependent, which inflates the variance by at most 3.
    expected = (2 * jitter - interval) ** 2 / (2 * (2 * jitter) ** 2)
    inversions = (np.diff(times) < 0).mean()
    assert abs(inversions - expected) < binomial_tolerance(expected, n - 1, 3.0)
    assert link.reordered == 0  # that counter is for the reorder option only
    order = delivery_order(deliveries)
    assert sorted(order) == list(range(n)) and overtaking_fraction(order) > 0.3
    assert np.all(np.diff(times[order]) >= 0)


def test_corruption_flips_exactly_one_bit():
    n, p = 20_000, 0.3
    link = make_link({"corrupt": "30%"})
    rng = np.random.default_rng(5)
    changed = 0
    for k in range(n):
        payload = rng.bytes(16)
        ((_, received),) = link.offer(payload, float(k))
        flipped = sum(bin(a ^ b).count("1") for a, b in zip(payload, received, strict=True))
        assert flipped in (0, 1)
        changed += flipped
    assert changed == link.corrupted
    assert abs(changed / n - p) < binomial_tolerance(p, n)


def test_corrupting_an_empty_payload_is_harmless():
    assert make_link({"corrupt": 1.0}).offer(b"", 1.0) == [(1.0, b"")]


def test_range_cuts_off_beyond_and_keeps_everything_within():
    link = make_link({"range": "50m"})
    distances = np.random.default_rng(3).uniform(0.0, 100.0, 10_000)
    for k, distance in enumerate(distances):
        deliveries = link.offer(b"pose", float(k), float(distance))
        assert deliveries == ([(float(k), b"pose")] if distance <= 50.0 else [])
    assert link.offer(b"edge", 0.0, 50.0) == [(0.0, b"edge")]
    assert link.out_of_range == link.dropped == int((distances > 50.0).sum())


# --- determinism, fast path, live changes, queue ------------------------------------------

BUSY = {
    "delay": "20ms",
    "jitter": "15ms",
    "delay_correlation": "25%",
    "distribution": "paretonormal",
    "loss_model": "gemodel",
    "ge_p": 0.05,
    "ge_r": 0.4,
    "duplicate": 0.05,
    "duplicate_correlation": 0.3,
    "reorder": 0.1,
    "reorder_gap": 3,
    "corrupt": 0.05,
    "range": 80.0,
}


def decisions(seed: int, child: int, n: int = 5_000) -> list:
    params = parse_links(BUSY).default
    link = Link(params, lambda: np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[child]))
    distances = np.linspace(0.0, 100.0, n)
    return [link.offer(b"state-message", k * 0.01, distances[k]) for k in range(n)]


def test_same_seed_same_decisions():
    assert decisions(42, 1) == decisions(42, 1)
    assert decisions(42, 1) != decisions(42, 2)


def test_perfect_link_fast_path_draws_nothing():
    # A Gilbert-Elliott chain that can never lose is perfect too, and is not even stepped.
    for params in (LinkParams.perfect(), LinkParams(loss_model="gemodel")):
        rng = np.random.default_rng(1)
        before = rng.bit_generator.state
        link = Link(params, lambda rng=rng: rng)
        payload = b"abc"
        for k in range(1000):
            ((at, received),) = link.offer(payload, k * 0.1, distance=1e9)
            assert at == k * 0.1 and received is payload
        assert rng.bit_generator.state == before
        assert link.received == 1000 and link.dropped == 0
    assert parse_links(None).is_perfect and LinkParams().is_perfect


def test_the_generator_is_made_on_the_first_draw_and_once():
    made = []

    def make_rng():
        made.append(1)
        return np.random.default_rng(3)

    link = Link(LinkParams.perfect(), make_rng)
    for k in range(100):
        link.offer(b"abc", k * 0.1)
    assert made == []  # a perfect link never draws
    link.set_params(parse_links({"loss": 0.5}).default)
    for k in range(100):
        link.offer(b"abc", 10.0 + k * 0.1)
    assert made == [1] and 0 < link.dropped < 100


def test_live_change_keeps_counters_and_clear_makes_it_perfect():
    link = make_link({"loss": 0.5})
    offer_many(link, 1000)
    dropped = link.dropped
    link.set_params(apply_change(link.params, {"clear": True}))
    assert link.params.is_perfect and link.params == LinkParams.perfect()
    offer_many(link, 1000)
    assert (link.received, link.dropped) == (2000, dropped)


def test_link_queue_orders_by_time_then_tiebreak():
    queue: LinkQueue[str] = LinkQueue()
    assert queue.next_due() is None and queue.pop_due(10.0) == []
    for at, seq, name in [(3.0, 0, "c"), (1.0, 5, "b"), (1.0, 2, "a"), (2.0, 1, "x")]:
        queue.push(at, seq, name)
    queue.push(1.0, 2, "a2")  # same time and tiebreak: push order
    assert queue.next_due() == 1.0 and len(queue) == 5
    assert queue.pop_due(0.5) == []
    assert queue.pop_due(2.0) == ["a", "a2", "b", "x"]
    assert queue.next_due() == 3.0 and queue.pop_due(3.0) == ["c"] and len(queue) == 0


# --- parsing -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "seconds"),
    [
        ("100ms", 0.1),
        ("1.5s", 1.5),
        ("250us", 250e-6),
        ("250µs", 250e-6),
        ("20ns", 2e-8),
        ("2e-3s", 2e-3),
        (0.2, 0.2),
        (1, 1.0),
        (0, 0.0),
    ],
)
def test_parse_duration(text, seconds):
    assert parse_duration(text, "links.delay") == pytest.approx(seconds)


@pytest.mark.parametrize(
    "bad", ["100", "-5ms", -0.1, True, "abc", "5 parsecs", math.nan, math.inf, None]
)
def test_parse_duration_errors_name_the_key(bad):
    with pytest.raises(ConfigError) as error:
        parse_duration(bad, "links.delay")
    assert error.value.key == "links.delay"


@pytest.mark.parametrize(
    ("text", "fraction"), [(0.2, 0.2), ("20%", 0.2), (1, 1.0), (0, 0.0), ("0.5%", 0.005)]
)
def test_parse_probability(text, fraction):
    assert parse_probability(text, "links.loss") == pytest.approx(fraction)


@pytest.mark.parametrize("bad", [1.5, "120%", "-1%", "0.2", True, -0.01, "20 percent"])
def test_parse_probability_errors(bad):
    with pytest.raises(ConfigError, match="links.loss"):
        parse_probability(bad, "links.loss")


def test_parse_length():
    assert parse_length(50, "k") == 50.0 and parse_length("1.5km", "k") == 1500.0
    assert parse_length("50m", "k") == 50.0 and parse_length(math.inf, "k") == math.inf
    for bad in (-1, "5ft", "m"):
        with pytest.raises(ConfigError):
            parse_length(bad, "k")


def test_out_of_range_probability_message():
    with pytest.raises(ConfigError) as error:
        parse_links({"loss": 1.5})
    assert str(error.value) == "links.loss: must be a probability in [0, 1], got 1.5"


def test_parse_links_units_and_overrides():
    config = parse_links(
        {
            "delay": "100ms",
            "jitter": "10ms",
            "loss": "20%",
            "range": 30,
            "override": [
                {"from": 1, "to": 2, "loss": 0.5, "distribution": "normal"},
                {"from": 2, "to": 1, "delay": "1.5s", "jitter": 0, "range": math.inf},
            ],
        }
    )
    assert isinstance(config, LinksConfig) and not config.is_perfect
    default = config.default
    assert (default.delay, default.jitter, default.loss, default.range) == (0.1, 0.01, 0.2, 30.0)
    one_two = config.for_link(1, 2)
    assert (one_two.loss, one_two.distribution, one_two.delay) == (0.5, "normal", 0.1)
    two_one = config.for_link(2, 1)
    assert (two_one.delay, two_one.jitter, two_one.loss, two_one.range) == (1.5, 0, 0.2, math.inf)
    assert config.for_link(0, 3) is default


def test_overrides_that_make_every_link_perfect():
    config = parse_links({"override": [{"from": 0, "to": 1, "loss": 0.0}]})
    assert config.is_perfect
    assert not parse_links({"override": [{"from": 0, "to": 1, "loss": 0.1}]}).is_perfect


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"lost": 0.1}, "links.lost"),
        ({"override": [{"from": 0, "to": 1, "dleay": "1ms"}]}, "links.override[0].dleay"),
        ({"delay": "-5ms"}, "links.delay"),
        ({"delay": -0.005}, "links.delay"),
        ({"jitter": "ten"}, "links.jitter"),
        ({"distribution": "gaussian"}, "links.distribution"),
        ({"loss_model": "markov"}, "links.loss_model"),
        ({"ge_1_h": 2}, "links.ge_1_h"),
        ({"reorder": 0.1}, "links.reorder"),  # no delay: netem refuses too
        ({"delay": 0.01, "reorder": 0.1, "reorder_gap": 0}, "links.reorder_gap"),
        ({"reorder_gap": 2.5}, "links.reorder_gap"),
        ({"loss_model": "state", "state_p13": 0.7, "state_p14": 0.5}, "links.state_p14"),
        ({"state_p31": 0.8, "state_p32": 0.5}, "links.state_p32"),
        ({"range": -1}, "links.range"),
        ({"override": {"from": 0, "to": 1}}, "links.override"),
        ({"override": [{"to": 1}]}, "links.override[0].from"),
        ({"override": [{"from": True, "to": 1}]}, "links.override[0].from"),
        ({"override": [{"from": 1, "to": 1}]}, "links.override[0].to"),
        ({"override": [{"from": 0, "to": 1}, {"from": 0, "to": 1}]}, "links.override[1]"),
        ({"override": [{"from": 0, "to": 1, "loss": "150%"}]}, "links.override[0].loss"),
    ],
)
def test_bad_tables_raise_config_error_naming_the_key(table, key):
    with pytest.raises(ConfigError) as error:
        parse_links(table)
    assert error.value.key == key


def test_unknown_key_suggests_the_right_one():
    with pytest.raises(ConfigError, match="did you mean 'loss'"):
        parse_links({"lost": 0.1})


def test_link_params_to_dict_is_json_and_round_trips():
    params = parse_links(BUSY).default
    values = link_params_to_dict(params)
    assert json.loads(json.dumps(values, allow_nan=False)) == values
    assert values["range"] == 80.0 and values["ge_r"] == 0.4
    assert link_params_to_dict(LinkParams())["range"] is None
    assert apply_change(LinkParams(), values) == params
    assert apply_change(params, {"clear": True} | link_params_to_dict(LinkParams())).is_perfect


def test_apply_change_is_partial_and_validated():
    params = parse_links({"delay": "10ms", "loss_model": "gemodel", "ge_p": 0.1}).default
    changed = apply_change(params, {"ge_p": "20%", "jitter": "2ms"})
    assert (changed.delay, changed.jitter, changed.ge_p) == (0.01, 0.002, 0.2)
    assert changed.ge_r_value == pytest.approx(0.8)  # r still follows 1 - p
    assert apply_change(params, {"clear": True, "loss": 0.1}) == LinkParams(loss=0.1)
    for change, key in [
        ({"bogus": 1}, "impair.bogus"),
        ({"clear": "yes"}, "impair.clear"),
        ({"loss": 7}, "impair.loss"),
    ]:
        with pytest.raises(ConfigError) as error:
            apply_change(params, change)
        assert error.value.key == key


@pytest.mark.parametrize("table", [
    {"delay": "100ms", "loss": 0.2}, {"loss": 0.5, "range": "3m"}, {"delay": "20ms"},
    {"delay": "0ms", "loss": 0.01, "jitter": "0ms"}])
def test_a_fixed_delay_and_random_loss_take_the_short_way_to_the_same_deliveries(table):
    """The same deliveries, counters and draws as every step of netem's order gives."""
    short, full = make_link(table, seed=3), make_link(table, seed=3)
    full._fixed = False
    assert short._fixed
    rng = np.random.default_rng(1)
    for k in range(2000):
        distance = float(rng.uniform(0.0, 5.0))
        assert short.offer(b"m%d" % k, k * 0.05, distance) == full.offer(b"m%d" % k, k * 0.05,
                                                                            distance)
    assert short.counters() == full.counters()
    assert short.counters()["dropped"] > 0 or "loss" not in table
    assert short._delayed_since_reorder == full._delayed_since_reorder
    assert short._rng.random() == full._rng.random()
    for table_off in ({"jitter": "1ms"}, {"loss_correlation": 0.25}, {"duplicate": 0.1},
                      {"corrupt": 0.1}, {"reorder": 0.1, "delay": "1ms"},
                      {"loss_model": "gemodel", "ge_p": 0.1}):
        assert not make_link({**table, **table_off})._fixed, table_off
