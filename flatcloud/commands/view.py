"""``flatcloud view URL``: the interactive window (flatcloud.client.window) with the render command's light flags."""

from __future__ import annotations

from flatcloud.commands import args as a
from flatcloud.commands.render import _size, add_light_arguments, add_smoothing_argument, background_from, settings_from
from flatcloud.commands.watch import add_codec_argument, codecs_of


def add_arguments(p) -> None:
    p.add_argument("url", help="server address, e.g. ws://127.0.0.1:8765")
    p.add_argument("--token", default="", help="access token, if the server asks for one")
    p.add_argument("--exit-after", type=a.integer(1), help="close after this many frames (scripts, tests)")
    p.add_argument("--screenshot", help="with --exit-after: save the last frame (.png/.exr)")
    add_codec_argument(p)
    add_smoothing_argument(p)
    add_light_arguments(p)
    p.set_defaults(size="1024x768")


def run(args) -> int:
    from flatcloud.client.gl_support import check_view
    from flatcloud.client.window import run_window
    from flatcloud.core.files import check_image_path

    a.server_urls(args.url)
    settings, size, background = settings_from(args), _size(args.size), background_from(args)
    check_view(size, args.slices or 1)
    if args.screenshot:
        check_image_path(args.screenshot)
        a.writable(args.screenshot, "--screenshot")
    return run_window(args.url, settings, args.camera, args.slices, size, background, args.token, args.exit_after, args.screenshot,
                      codecs=codecs_of(args), smoothing_on=args.smoothing_on)
