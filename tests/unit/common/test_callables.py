import functools

from services.common.callables import takes_keyword


def test_takes_keyword_sees_named_parameters_kwargs_and_partials():
    def plain(obs, n): ...

    def seeded(obs, n, seed=None): ...

    def open_ended(obs, n, **kw): ...

    async def async_seeded(obs, n, *, seed=None): ...

    assert not takes_keyword(plain, "seed")
    assert takes_keyword(seeded, "seed") and takes_keyword(async_seeded, "seed")
    assert takes_keyword(open_ended, "deadline_s")
    assert takes_keyword(functools.partial(seeded, seed=1), "seed")
    assert not takes_keyword(None, "seed") and not takes_keyword(len, "seed")  # no method / no signature
