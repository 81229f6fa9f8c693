"""``wamcore serve``: expose a policy over a websocket (127.0.0.1 unless --host)."""

from __future__ import annotations


def register(sub) -> None:
    from wamcore.serve.openpi import add_layout_args
    from wamcore.serve.server import API_KEY_ENV, DEFAULT_MAX_FRAME_BYTES, IMAGE_RESIZE, IMAGE_RESIZES, PROTOCOLS

    p = sub.add_parser("serve", help="serve a policy over a websocket (openpi's protocol, msgpack)")
    p.add_argument("--policy", required=True,
                   help="zero | scripted | module:factory | checkpoint/export folder | hub id org/name")
    p.add_argument("--revision", help="branch, tag or commit of a hub id --policy")
    p.add_argument("--host", default="127.0.0.1",
                   help="bind address (default 127.0.0.1: local only); any other needs an API key or --insecure")
    p.add_argument("--port", type=int, default=8765, help="port (0: any free port)")
    p.add_argument("--horizon", type=int, default=8, help="chunk length of the built-in zero policy")
    p.add_argument("--protocol", choices=PROTOCOLS, default="openpi",
                   help="openpi: openpi's websocket protocol, one unbatched observation per call (default); "
                        "wamcore: batched, with episode ids and resets")
    p.add_argument("--max-frame-mb", type=float, default=DEFAULT_MAX_FRAME_BYTES / 2**20,
                   help="largest request frame accepted, MiB (default %(default)g); larger ones close the connection")
    p.add_argument("--api-key-file", metavar="FILE",
                   help=f"refuse connections without this key (openpi's api_key; default: ${API_KEY_ENV} if set)")
    p.add_argument("--insecure", action="store_true",
                   help="serve a non-loopback --host without an API key (anyone who reaches the port drives the policy)")
    p.add_argument("--replan-steps", type=int, metavar="N",
                   help="openpi clients that send no wamcore/step execute N actions of each chunk (openpi's "
                        "LIBERO example: 5): the server counts their steps in N per call, so chunk ensembling "
                        "blends the right actions; without it an ensembling policy needs the episode keys")
    p.add_argument("--image-resize", choices=IMAGE_RESIZES, default=IMAGE_RESIZE,
                   help="openpi requests' images of another size than the policy's: resized as the evaluation "
                        "does (default %(default)s), or none (refused)")
    from wamcore.cli.flags import add_learned_policy_args

    add_learned_policy_args(p)
    add_layout_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import logging

    from wamcore.cli.flags import inference_from_args
    from wamcore.errors import UsageError
    from wamcore.eval.policies import resolve_policy
    from wamcore.serve.openpi import layout_from_args
    from wamcore.serve.server import PolicyServer, check_bind, read_api_key

    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port: expected 0..65535, got {args.port}")
    api_key = read_api_key(args.api_key_file)
    check_bind(args.host, api_key, args.insecure)  # before the policy loads
    try:
        if not args.max_frame_mb > 0:
            raise ValueError(f"--max-frame-mb {args.max_frame_mb}: expected a positive size")
        if args.replan_steps is not None and args.replan_steps < 1:
            raise ValueError(f"--replan-steps {args.replan_steps}: expected a positive number of actions")
        layout = layout_from_args(args)
        inference = inference_from_args(args)
        policy = resolve_policy(args.policy, horizon=args.horizon, revision=args.revision, weights=args.weights,
                                inference=inference, trust_remote_code=args.trust_remote_code)
        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
        server = PolicyServer(policy, host=args.host, port=args.port, protocol=args.protocol, layout=layout,
                              max_frame_bytes=max(1, int(args.max_frame_mb * 2**20)), api_key=api_key,
                              insecure=args.insecure, replan_steps=args.replan_steps, image_resize=args.image_resize)
    except (ValueError, TypeError) as exc:  # a --policy that names nothing loadable, or a bad flag
        raise UsageError(str(exc)) from exc
    server.start()  # a port in use fails here at once (ServeError: exit 2)
    print(f"serving {policy.metadata().get('name', args.policy)} on {server.url} ({args.protocol} protocol, "
          f"{'API key required' if api_key else 'no API key'})", flush=True)
    if server.ensemble and args.protocol == "openpi":
        how = (f"clients without wamcore/step are counted {args.replan_steps} steps per call"
               if args.replan_steps else "clients must send wamcore/episode_id and wamcore/step, or the server "
               "needs --replan-steps N")
        print(f"chunk ensembling on (chunk_ensemble={server.ensemble}): {how}; a client running several episodes "
              f"on one connection sends {{'wamcore/reset': True}} between them (or reconnects)", flush=True)
    try:
        server._thread.join()
    except KeyboardInterrupt:
        server.stop()
    return 0
