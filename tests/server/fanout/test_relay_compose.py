"""docker/compose.yaml, checked without a Docker engine (none here): the file is parsed, never run.

Every flatcloud service's command (or its image's default CMD) must be a command line the real CLI parser accepts,
with NATS options and URLs that pass the same checks as at start-up; the relays and the origin must point at the nats
service on the port it listens on; the viewers at services and ports that exist; published host ports must not
collide and each must reach a port the service's command listens on; healthchecks must ask the ports the commands
serve; the nats service's flags must be flags the installed nats-server has.
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path
from urllib.parse import urlsplit

import pytest

yaml = pytest.importorskip("yaml")

from flatcloud.commands import build_parser  # noqa: E402
from helpers import ROOT

DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
NATS_PORT = 4222            # nats-server's client port unless -p says otherwise


def services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def dockerfile(svc: dict) -> Path:
    build = svc["build"]
    return (COMPOSE.parent / build["context"] / build["dockerfile"]).resolve()


def instruction(path: Path, name: str) -> list[str] | None:
    """A Dockerfile's ENTRYPOINT or CMD in exec form (a JSON list), or None."""
    for line in path.read_text().splitlines():
        if line.startswith(name + " "):
            return json.loads(line[len(name) + 1:])
    return None


def argv(svc: dict) -> tuple[list[str], list[str]]:
    """(entrypoint, command) the container runs: the service's own, else its image's."""
    path = dockerfile(svc)
    entry = svc.get("entrypoint", instruction(path, "ENTRYPOINT"))
    return list(entry or []), list(svc.get("command", instruction(path, "CMD") or []))


def flatcloud_services() -> dict:
    return {name: svc for name, svc in services().items() if argv(svc)[0] == ["flatcloud"]}


def parsed(command: list[str]):
    try:
        return build_parser().parse_args(command)
    except SystemExit as exc:                       # argparse printed why
        raise AssertionError(f"not a flatcloud command line: {command}") from exc


def published(svc: dict) -> list[tuple[int, int]]:
    """(host port, container port) of each ``ports:`` entry."""
    out = []
    for entry in svc.get("ports", []):
        host, container = str(entry).rsplit(":", 1) if ":" in str(entry) else (None, str(entry))
        out.append((int(host.rsplit(":", 1)[-1]) if host else int(container), int(container)))
    return out


def viewer_urls(args) -> list[str]:
    """The server addresses a ``watch`` or ``render`` command connects to (render's source may be a file)."""
    if args.command == "watch":
        return [u for arg in args.url for u in arg.split(",")]
    if args.command == "render" and args.source.startswith(("ws://", "wss://")):
        return args.source.split(",")
    return []


def listens(args) -> dict[int, str]:
    """Container port -> the address a flatcloud command listens on there (its WebSocket and its ops port)."""
    out = {}
    if getattr(args, "port", None) is not None and args.command in ("serve", "relay"):
        out[args.port] = args.host
    if getattr(args, "ops_port", None) is not None:
        out[args.ops_port] = args.ops_host
    return out


def test_the_compose_file_is_what_the_readme_describes():
    s = services()
    assert {"nats", "server", "relay-a", "relay-b"} <= set(s)
    assert all(dockerfile(svc).is_file() for svc in s.values())
    assert [name for name, svc in flatcloud_services().items() if argv(svc)[1][0] == "relay"] == ["relay-a", "relay-b"]


def test_every_flatcloud_service_runs_a_real_cli_invocation():
    from flatcloud.server.fanout.nats_stream import NatsOptions, check_weather

    for name, svc in flatcloud_services().items():
        _, command = argv(svc)
        with pytest.raises(SystemExit) as help_exit:
            build_parser().parse_args([command[0], "--help"])
        assert help_exit.value.code == 0, name
        args = parsed(command)
        assert args.command == command[0] and callable(args.run), name
        if getattr(args, "nats", None):
            secrets = mounted_secrets(svc)
            for flag in ("nats_password_file", "nats_signing_key", "nats_verify_key"):
                path = getattr(args, flag, None)
                assert path is None or path in secrets, f"{name}: --{flag.replace('_', '-')} {path} is no secret it mounts"
            if args.nats_password_file:                 # the secret's contents exist only in the container
                assert "environment" in secrets[args.nats_password_file], name
                args.nats_password_file = str(COMPOSE)
            NatsOptions.from_args(args)             # the URL and credential checks `serve`/`relay` run at start-up
            check_weather(args.weather)
        for url in viewer_urls(args):
            assert urlsplit(url).scheme in ("ws", "wss"), (name, url)
    # the images' default commands are real invocations too
    for path in sorted(DOCKER.glob("Dockerfile.*")):
        if instruction(path, "ENTRYPOINT") == ["flatcloud"]:
            parsed(instruction(path, "CMD") or [])


NATS_CONF = DOCKER / "nats.conf"


def nats_conf_value(key: str) -> str | None:
    found = re.search(rf"^{key}:\s*(\S+)\s*$", NATS_CONF.read_text(), re.M)
    return found[1] if found else None


def nats_listens() -> tuple[str, int, int | None]:
    """(service name, client port, monitoring port) of the nats service: its flags, else docker/nats.conf."""
    (name, svc), = [(n, s) for n, s in services().items() if argv(s)[0] == ["nats-server"]]
    cmd = argv(svc)[1]
    conf_port, conf_http = nats_conf_value("port"), nats_conf_value("http_port")
    port = int(cmd[cmd.index("-p") + 1]) if "-p" in cmd else int(conf_port or NATS_PORT)
    http = int(cmd[cmd.index("-m") + 1]) if "-m" in cmd else (int(conf_http) if conf_http else None)
    return name, port, http


def mounted_secrets(svc: dict) -> dict[str, dict]:
    """In-container path -> the top-level secret a service mounts there (compose puts them in /run/secrets)."""
    top = yaml.safe_load(COMPOSE.read_text()).get("secrets", {})
    out = {}
    for name in svc.get("secrets", []):
        assert name in top, f"secret {name} is not declared"
        out[f"/run/secrets/{name}"] = top[name]
    return out


def test_the_origin_and_the_relays_point_at_the_nats_service():
    name, port, _ = nats_listens()
    s = flatcloud_services()
    pointing = {n: parsed(argv(svc)[1]) for n, svc in s.items() if getattr(parsed(argv(svc)[1]), "nats", None)}
    assert set(pointing) == {"server", "relay-a", "relay-b"}
    weathers = {args.weather for args in pointing.values()}
    assert len(weathers) == 1                       # the relays read the stream the origin writes
    for n, args in pointing.items():
        for url in args.nats.split(","):
            u = urlsplit(url)
            assert (u.scheme, u.hostname, u.port) == ("nats", name, port), (n, url)
        assert name in s[n].get("depends_on", {}) or any(name in services()[d].get("depends_on", {}) for d in s[n].get("depends_on", {})), n


def test_viewers_point_at_services_and_ports_that_serve_them():
    s = services()
    serving = {n: listens(parsed(argv(svc)[1])) for n, svc in flatcloud_services().items()}
    viewers = {n: viewer_urls(parsed(argv(svc)[1])) for n, svc in flatcloud_services().items()}
    viewers = {n: urls for n, urls in viewers.items() if urls}
    assert len(viewers) >= 2
    for n, urls in viewers.items():
        for url in urls:
            u = urlsplit(url)
            assert u.hostname in s and u.port in serving[u.hostname], (n, url)
            assert serving[u.hostname][u.port] == "0.0.0.0", (n, url)          # reachable from another container
            assert u.hostname in s[n].get("depends_on", {}), (n, url)
    assert sum(urlsplit(u).hostname.startswith("relay-") for u in viewers["viewer-a"]) == 2   # fails over between the relays


def test_published_ports_do_not_collide_and_reach_a_listening_port():
    name, nats_port, nats_http = nats_listens()
    host_ports: dict[int, str] = {}
    for n, svc in services().items():
        for host, container in published(svc):
            assert host not in host_ports, f"host port {host}: {host_ports.get(host)} and {n}"
            host_ports[host] = n
            if n != name:
                assert listens(parsed(argv(svc)[1])).get(container) == "0.0.0.0", (n, container)
            else:
                assert container in (nats_port, nats_http), (n, container)
    assert len(host_ports) >= 6


def test_healthchecks_ask_the_ports_the_commands_serve():
    _, _, nats_http = nats_listens()
    for n, svc in services().items():
        check = svc.get("healthcheck")
        if check is None:
            continue
        port = int(re.search(r"http://127\.0\.0\.1:(\d+)/healthz", " ".join(check["test"]))[1])
        if argv(svc)[0] == ["nats-server"]:
            assert port == nats_http, n
        else:
            args = parsed(argv(svc)[1])
            assert port == args.ops_port, n
    for n, svc in services().items():
        for dep, cond in (svc.get("depends_on") or {}).items():
            assert dep in services(), (n, dep)
            if cond.get("condition") == "service_healthy":
                assert "healthcheck" in services()[dep], (n, dep)


def test_the_nats_service_uses_flags_the_installed_nats_server_has():
    from flatcloud.testing.nats import nats_server_binary

    try:
        binary = nats_server_binary()
    except Exception as exc:                        # the relay extra is not installed
        pytest.skip(str(exc))
    usage = subprocess.run([binary, "--help"], capture_output=True, text=True, timeout=30)
    known = set(re.findall(r"(?<![\w-])(--?[A-Za-z_]+)", usage.stdout + usage.stderr))
    (_, svc), = [(n, s) for n, s in services().items() if argv(s)[0] == ["nats-server"]]
    cmd = argv(svc)[1]
    flags = [t for t in cmd if t.startswith("-")]
    assert set(flags) <= known, set(flags) - known
    conf = cmd[cmd.index("-c") + 1]
    assert any(v.split(":")[:2] == ["./nats.conf", conf] for v in svc["volumes"])       # docker/nats.conf, mounted
    assert re.search(r"^jetstream \{", NATS_CONF.read_text(), re.M) and "authorization" in NATS_CONF.read_text()
    for var in re.findall(r"\$(FLATCLOUD_\w+)", NATS_CONF.read_text()):
        assert var in svc["environment"], var


def test_the_origin_signs_and_the_relays_hold_only_the_public_key():
    top = yaml.safe_load(COMPOSE.read_text())["secrets"]
    s = flatcloud_services()
    origin = parsed(argv(s["server"])[1])
    key = Path(top[Path(origin.nats_signing_key).name]["file"])
    for n in ("relay-a", "relay-b"):
        args = parsed(argv(s[n])[1])
        pub = Path(top[Path(args.nats_verify_key).name]["file"])
        assert (pub.stem, pub.suffix, key.suffix) == (key.stem, ".pub", ".key"), n
        assert not any("key" in str(top[x].get("file", "")).rsplit(".", 1)[-1] for x in s[n]["secrets"]), n
    assert "keys/" in (DOCKER.parent / ".gitignore").read_text()


def test_nats_conf_grants_what_its_comments_say(tmp_path):
    """docker/nats.conf on a real nats-server: nobody gets in without a password, the origin publishes and the
    relays read the weather, and a relay cannot publish a frame."""
    pytest.importorskip("nats")
    from flatcloud.testing.nats import LocalNatsServer, nats_server_binary
    from flatcloud.server.fanout.nats_stream import ensure_stream

    try:
        nats_server_binary()
    except Exception as exc:
        pytest.skip(str(exc))
    import asyncio

    import nats
    from nats.errors import Error as NatsError

    env = {"FLATCLOUD_NATS_ORIGIN_PASSWORD": "origin-secret-0123", "FLATCLOUD_NATS_RELAY_PASSWORD": "relay-secret-4567"}
    conf = NATS_CONF.read_text().replace("/var/lib/flatcloud/jetstream", str(tmp_path / "js"))
    conf = re.sub(r"^(port|http_port):.*$", "", conf, flags=re.M)          # the test's own ports
    server = LocalNatsServer(tmp_path / "nats", conf=conf, env=env).start()

    async def main():
        with pytest.raises(NatsError, match="Authorization Violation"):
            await nats.connect(server.url, allow_reconnect=False, max_reconnect_attempts=0)
        errors: list = []

        async def on_error(exc):
            errors.append(str(exc))
        origin = await nats.connect(server.url, user="origin", password=env["FLATCLOUD_NATS_ORIGIN_PASSWORD"], error_cb=on_error)
        relay = await nats.connect(server.url, user="relay", password=env["FLATCLOUD_NATS_RELAY_PASSWORD"], error_cb=on_error)
        try:
            js = origin.jetstream()
            await ensure_stream(js, "default", 30)
            await ensure_stream(js, "default", 60)                 # a restart with another retention updates it
            live: list = []

            async def take(msg):
                live.append(msg.data)
            await relay.subscribe("flatcloud.default.>", cb=take)
            await relay.flush()                                   # the subscription is in place before the publish
            await js.publish("flatcloud.default.meta", b"origin's")
            last = await relay.jetstream().get_last_msg("FLATCLOUD_DEFAULT", "flatcloud.default.meta")
            await relay.publish("flatcloud.default.atlas.key", b"relay's")
            await relay.flush()
            for _ in range(100):
                if errors and live:
                    break
                await asyncio.sleep(0.02)
            return last.data, live, errors
        finally:
            await origin.close()
            await relay.close()

    try:
        last, live, errors = asyncio.run(main())
    finally:
        server.stop()
    assert last == b"origin's" and live == [b"origin's"]
    assert errors == ['nats: permissions violation for publish to "flatcloud.default.atlas.key"']
