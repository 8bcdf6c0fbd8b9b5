"""The one config builder: multicast scouting off, explicit 127.0.0.1 endpoints only."""

import json

import pytest
import zenoh

from protocol import zenoh_config as zc


def _cfg(c: zenoh.Config, path: str):
    return json.loads(c.get_json(path))


def _all_endpoints(c):
    eps = []
    for sect in ("listen", "connect"):
        v = _cfg(c, f"{sect}/endpoints")
        eps += v if isinstance(v, list) else [e for lst in v.values() for e in lst]
    return eps


@pytest.mark.parametrize("make", [
    lambda: zc.session_config(),
    lambda: zc.peer_config(connect=["tcp/127.0.0.1:7447"]),
    lambda: zc.client_config(),
    lambda: zc.router_config(),
])
def test_defaults_disable_multicast_and_use_loopback_only(make):
    c = make()
    assert _cfg(c, "scouting/multicast/enabled") is False
    assert _cfg(c, "scouting/multicast/listen") is False
    assert _cfg(c, "scouting/gossip/multihop") is False
    eps = _all_endpoints(c)
    assert eps, "explicit endpoints expected"
    for ep in eps:
        proto, host, _ = zc.endpoint_host(ep)
        assert proto == "tcp" and host == "127.0.0.1", ep


def test_default_peer_listens_on_ephemeral_loopback_port():
    c = zc.session_config()
    assert _cfg(c, "mode") == "peer"
    assert _cfg(c, "listen/endpoints") == ["tcp/127.0.0.1:0"]


def test_client_connects_to_router_and_does_not_listen():
    c = zc.client_config(["tcp/127.0.0.1:7555"])
    assert _cfg(c, "mode") == "client"
    assert _cfg(c, "connect/endpoints") == ["tcp/127.0.0.1:7555"]
    assert _cfg(c, "listen/endpoints") == []


@pytest.mark.parametrize("kw", [
    dict(listen=["tcp/0.0.0.0:7447"]),
    dict(connect=["tcp/192.168.1.2:7447"]),
    dict(connect=["tcp/localhost:7447"]),
    dict(listen=["tcp/[::]:7447"]),
    dict(listen=["nonsense"]),
    dict(mode="client", listen=[]),                       # client without router
    dict(mode="bogus"),
    dict(extra={"scouting/multicast/enabled": True}),
    dict(extra={"connect/endpoints": ["tcp/10.0.0.1:7447"]}),
])
def test_rejected(kw):
    with pytest.raises(ValueError):
        zc.session_config(**kw)


def test_allow_remote_lifts_only_the_address_check():
    c = zc.session_config(listen=["tcp/0.0.0.0:7447"], allow_remote=True)
    assert _cfg(c, "scouting/multicast/enabled") is False


def test_extra_keys_are_applied_and_checked_by_zenoh():
    c = zc.session_config(extra={"transport/link/tx/lease": 5000})
    assert _cfg(c, "transport/link/tx/lease") == 5000
    with pytest.raises(Exception):
        zc.session_config(extra={"transport/link/tls/no_such_key": 1})


def test_tls_keys_are_zenoh_1x_keys(tmp_path):
    tls = zc.TlsFiles(ca=tmp_path / "ca.pem", cert=tmp_path / "c.pem", key=tmp_path / "k.pem")
    c = zc.session_config(mode="client", connect=["tls/127.0.0.1:7447"], tls=tls)
    t = _cfg(c, "transport/link/tls")
    assert t["root_ca_certificate"] == str(tmp_path / "ca.pem")
    assert t["connect_certificate"] == str(tmp_path / "c.pem")
    assert t["connect_private_key"] == str(tmp_path / "k.pem")
    assert t["enable_mtls"] is True
    assert _cfg(c, "transport/link/protocols") == ["tls"]
    with pytest.raises(ValueError):            # TLS profile with a tcp endpoint
        zc.session_config(mode="client", connect=["tcp/127.0.0.1:7447"], tls=tls)


def test_endpoint_host_parses_params():
    assert zc.endpoint_host("tls/127.0.0.1:7447?x=y#z=1") == ("tls", "127.0.0.1", 7447)
