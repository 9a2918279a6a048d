"""The signing key file (owner-only permissions, 64 hex digits, never in the config or its errors) and the
signing timestamp that persists across runs (a lease ahead of use, kill -9 and clock steps back)."""

from __future__ import annotations

import asyncio
import os

import pytest

import slot_companion.mavlink.link as link_mod
from slot_companion.config import load_config
from slot_companion.mavlink.link import (
    SIGNING_EPOCH_S,
    LinkError,
    MavlinkLink,
    load_signing_key,
    read_signing_timestamp,
)

KEY_HEX = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"
T_WALL = 1.8e9  # s, a UNIX time in 2027


def _key_file(tmp_path, text=KEY_HEX + "\n", mode=0o600, name="mavlink.key"):
    path = tmp_path / name
    path.write_text(text)
    path.chmod(mode)
    return path


def _ts(t_wall: float) -> int:
    return int((t_wall - SIGNING_EPOCH_S) * 1e5)


def test_key_file_permissions_and_contents(tmp_path):
    good = _key_file(tmp_path)
    assert load_signing_key(str(good)) == bytes.fromhex(KEY_HEX)
    assert load_signing_key("") is None
    assert load_signing_key(str(_key_file(tmp_path, KEY_HEX.upper(), name="upper.key"))) == bytes.fromhex(KEY_HEX)
    for mode in (0o644, 0o640, 0o604, 0o660):
        path = _key_file(tmp_path, mode=mode, name=f"k{mode:o}")
        with pytest.raises(LinkError, match=rf"^MAVLink signing key file {path}: mode 0{mode:o} .* owner only") as e:
            load_signing_key(str(path))
        assert KEY_HEX not in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(LinkError, match=r"nonexistent\.key: No such file"):
        load_signing_key(str(tmp_path / "nonexistent.key"))
    for text in (KEY_HEX[:-2], KEY_HEX + "00", "zz" * 32, "", "\xe9" * 64):
        path = _key_file(tmp_path, text, name="bad.key")
        with pytest.raises(LinkError, match=r"bad\.key: must hold 64 hex digits") as e:
            load_signing_key(str(path))
        assert text.strip() == "" or text not in str(e.value)
    (tmp_path / "dir.key").mkdir(mode=0o700)
    with pytest.raises(LinkError, match="not a regular file"):
        load_signing_key(str(tmp_path / "dir.key"))
    (tmp_path / "link.key").symlink_to(good)
    with pytest.raises(LinkError, match="symbolic link"):
        load_signing_key(str(tmp_path / "link.key"))
    # the link refuses at construction, before any I/O
    with pytest.raises(LinkError, match="mode 0644"):
        MavlinkLink("udpin:127.0.0.1:0", signing_key_file=str(_key_file(tmp_path, mode=0o644, name="open.key")))


def test_config_names_the_key_file_never_the_key(tmp_path):
    path = _key_file(tmp_path)
    cfg = load_config([], [f"mavlink.signing_key_file={path}"])
    assert KEY_HEX not in repr(cfg.model_dump(mode="json"))
    link = MavlinkLink.from_config(cfg.mavlink)
    assert link.signing and link.mav.signing.secret_key == bytes.fromhex(KEY_HEX)
    with pytest.raises(ValueError, match="signing_key_hex is no longer read.*signing_key_file") as e:
        load_config([], [f"mavlink.signing_key_hex={KEY_HEX}"])
    assert KEY_HEX not in str(e.value)
    with pytest.raises(ValueError, match="looks like a key, not a path") as e:
        load_config([], [f"mavlink.signing_key_file={KEY_HEX}"])
    assert KEY_HEX not in str(e.value)


@pytest.mark.asyncio
async def test_signing_timestamp_persists_across_runs_and_clock_steps_back(tmp_path):
    key = str(_key_file(tmp_path))
    state = tmp_path / "mavlink.key.timestamp"
    wall = [T_WALL]
    run1 = await MavlinkLink("udpin:127.0.0.1:0", signing_key_file=key, wall_clock=lambda: wall[0]).start()
    assert run1.mav.signing.timestamp == _ts(T_WALL)
    for _ in range(50):  # each signed frame takes the next timestamp
        run1.send_heartbeat()
    used = run1.mav.signing.timestamp
    leased = read_signing_timestamp(str(state))  # on disk from start(): what a kill -9 would leave
    assert leased >= used + 5 * 100_000 and oct(state.stat().st_mode & 0o777) == "0o600"
    # a second process started now (after a kill -9 of the first) with the clock an hour back
    wall[0] = T_WALL - 3600.0
    run2 = MavlinkLink("udpin:127.0.0.1:0", signing_key_file=key, wall_clock=lambda: wall[0])
    await run2.start()
    assert run2.mav.signing.timestamp == leased + 1 > used
    await run2.close()
    await run1.close()
    # a clean close stores the exact timestamp; the next run starts right above it, the clock still behind
    last = run1.mav.signing.timestamp
    assert read_signing_timestamp(str(state)) == last
    run3 = await MavlinkLink("udpin:127.0.0.1:0", signing_key_file=key, wall_clock=lambda: wall[0]).start()
    assert run3.mav.signing.timestamp == last + 1
    await run3.close()
    # with the clock right again, the clock wins
    wall[0] = T_WALL + 60.0
    run4 = await MavlinkLink("udpin:127.0.0.1:0", signing_key_file=key, wall_clock=lambda: wall[0]).start()
    assert run4.mav.signing.timestamp == _ts(T_WALL + 60.0)
    await run4.close()


@pytest.mark.asyncio
async def test_signing_timestamp_follows_the_clock_and_its_lease_is_renewed(tmp_path, monkeypatch):
    monkeypatch.setattr(link_mod, "HOUSEKEEPING_PERIOD_S", 0.01)
    monkeypatch.setattr(link_mod, "SIGNING_SAVE_PERIOD_S", 0.02)
    state = tmp_path / "state" / "signing.timestamp"
    state.parent.mkdir()
    wall = [T_WALL]
    link = await MavlinkLink("udpin:127.0.0.1:0", signing_key_file=str(_key_file(tmp_path)),
                             signing_timestamp_file=str(state), wall_clock=lambda: wall[0]).start()  # fmt: skip
    try:
        wall[0] += 30.0
        deadline = asyncio.get_running_loop().time() + 2.0
        while read_signing_timestamp(str(state)) < _ts(wall[0]):
            assert asyncio.get_running_loop().time() < deadline, "lease not renewed"
            await asyncio.sleep(0.01)
        assert link.mav.signing.timestamp >= _ts(wall[0])  # follows the wall clock, not just the frame count
        assert not (tmp_path / "mavlink.key.timestamp").exists()  # the configured path is used
    finally:
        await link.close()


@pytest.mark.asyncio
async def test_bad_timestamp_state_is_a_link_error(tmp_path):
    key = str(_key_file(tmp_path))
    (tmp_path / "mavlink.key.timestamp").write_text("garbage\n")
    with pytest.raises(LinkError, match=r"mavlink\.key\.timestamp: not a timestamp"):
        await MavlinkLink("udpin:127.0.0.1:0", signing_key_file=key).start()
    os.remove(tmp_path / "mavlink.key.timestamp")
    with pytest.raises(LinkError, match="cannot write MAVLink signing timestamp file .*No such file"):
        await MavlinkLink("udpin:127.0.0.1:0", signing_key_file=key,
                          signing_timestamp_file=str(tmp_path / "no" / "dir")).start()  # fmt: skip
