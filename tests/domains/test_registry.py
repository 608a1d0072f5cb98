"""carrl.domains: every domain registers itself, is found by name or id, and names its needs."""

from __future__ import annotations

import subprocess
import sys

import pytest

from carrl.domains import BUILT_IN, DOMAINS, Domain, domain_names, get_domain, with_defaults


@pytest.mark.parametrize("name", sorted(BUILT_IN))
def test_each_built_in_domain_carries_what_sweeps_and_training_need(name: str) -> None:
    if name == "minatar-breakout":
        pytest.importorskip("minatar", reason="pip install carrl[minatar]")
    domain = get_domain(name)
    assert domain.name == name and get_domain(domain.env_id) is domain
    assert domain.n_obs == len(domain.obs_names) and domain.n_actions >= 2
    assert domain.sensor().n_obs == domain.n_obs
    for hook in (domain.make_batch, domain.check_options, domain.make_train_env,
                 domain.selection_batch, domain.selection_score):
        assert callable(hook)
    assert isinstance(domain.check_options({}), dict)


def test_unknown_domains_and_options_are_refused_naming_the_known_ones() -> None:
    with pytest.raises(ValueError, match="known"):
        get_domain("pong")
    with pytest.raises(ValueError, match="no options"):
        with_defaults("x", {"speed": 1}, {"duration": 3})
    with pytest.raises(ValueError, match="no sensor"):
        get_domain("cartpole").sensor("radar")
    assert set(BUILT_IN) <= set(domain_names())
    assert all(isinstance(d, Domain) for d in DOMAINS.values())


def test_importing_the_registry_imports_no_simulator() -> None:
    """A domain's package (and its simulator) is imported when the domain is first asked for."""
    code = ("import sys, carrl.domains; "
            "assert not any(m.startswith(('carrl.domains.', 'highway_env', 'pyrvo')) "
            "for m in sys.modules), sorted(m for m in sys.modules if m.startswith('carrl'))")
    subprocess.run([sys.executable, "-c", code], check=True)
