"""Vehicle identities and zenoh keys (sans-I/O). The key-expression check
borrows zenoh's KeyExpr, which needs no session: none opens here."""

from __future__ import annotations

import pytest

from gcs_bridge.zenoh.keys import KeyNameError, KeySpace, VehicleIdentity, key_matches


@pytest.mark.parametrize("instance, vehicle_id, sysid, network", [
    (0, 1, 1, 0),
    (253, 254, 254, 0),      # the last sysid of network 0
    (254, 255, 1, 1),        # the first of network 1: sysid starts again at 1
    (507, 508, 254, 1),
    (508, 509, 1, 2),
    (999, 1000, 238, 3),
])
def test_vehicle_i_is_id_1_plus_i_in_network_i_div_254_with_sysid_1_plus_i_mod_254(instance, vehicle_id, sysid,
                                                                                    network):
    assert VehicleIdentity.of_instance(instance) == VehicleIdentity(vehicle_id, sysid, network)


@pytest.mark.parametrize("kwargs, words", [
    ({"vehicle_id": 0, "sysid": 1}, "vehicle_id"),
    ({"vehicle_id": 1, "sysid": 0}, "sysid"),
    ({"vehicle_id": 1, "sysid": 256}, "sysid"),
    ({"vehicle_id": 1, "sysid": 1, "network": -1}, "network"),
    ({"vehicle_id": True, "sysid": 1}, "vehicle_id"),
    ({"vehicle_id": 1.0, "sysid": 1}, "vehicle_id"),
])
def test_an_identity_cannot_be_built_invalid(kwargs, words):
    with pytest.raises(KeyNameError, match=words):
        VehicleIdentity(**kwargs)
    with pytest.raises(KeyNameError, match="instance"):
        VehicleIdentity.of_instance(-1)


def test_keys_under_the_prefix_and_the_swarm_key():
    keys = KeySpace("site/a")
    assert keys.telemetry(300, "attitude") == "site/a/300/attitude"
    assert (keys.status(3), keys.alive(3), keys.command(3, "arm"), keys.ack(3)) == (
        "site/a/3/status", "site/a/3/alive", "site/a/3/cmd/arm", "site/a/3/cmd/ack")
    assert keys.swarm_state("w7") == "site/a/swarm/w7/state"
    for bad in ("", "a/b", "w*", "$x"):
        with pytest.raises(KeyNameError, match="worker"):
            keys.swarm_state(bad)
    with pytest.raises(KeyNameError, match="prefix"):
        KeySpace("a/*")


KEYS = ["mavquad/1/attitude", "mavquad/255/attitude", "mavquad/1/cmd/arm", "mavquad/swarm/w0/state",
        "mavquad/12/status", "other/1/attitude", "mavquad/1"]
PATTERNS = ["mavquad/*/attitude", "mavquad/**", "mavquad/1/*", "mavquad/1/**", "**", "mavquad/*/cmd/*",
            "mavquad/**/arm", "mavquad/1$*/status", "mavquad/$*5$*/attitude", "mavquad/*", "*/1/**",
            "mavquad/**/attitude", "mavquad/swarm/*/state", "mavquad/1/attitude"]


def test_key_matching_agrees_with_zenoh():
    zenoh = pytest.importorskip("zenoh")
    for pattern in PATTERNS:
        for key in KEYS:
            expected = zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(key))
            assert key_matches(pattern, key) is expected, (pattern, key)
