# The runtime as containers: one container per service of a launch profile, all on one
# zenoh router (every session is a client of `router`, so the same file works when the
# services are spread over hosts: point connect at the router host instead).
#
#   docker compose -f docker/compose.yaml build
#   HTD_CHECKPOINT=/checkpoints/htd-1 docker compose -f docker/compose.yaml --profile eval up
#   HTD_PROFILE=collect docker compose -f docker/compose.yaml --profile teleop up
#
# `eval`: sim + lbc + ik + retarget + policy (htd/profiles/eval.toml, lockstep).
# `teleop`: sim + lbc + ik + retarget + teleop + recorder (htd/profiles/collect.toml);
# set HTD_PROFILE=collect so the sim waits for teleop instead of the policy.
# Checkpoints live in the `checkpoints` volume (the training container writes run folders
# there); the policy runs HTD_CHECKPOINT and watches it for new steps; hot-swap with
#   docker compose -f docker/compose.yaml exec policy htd policy load /checkpoints/htd-2 \
#     --bus mode=client --bus 'connect=["tcp/router:7447"]' --bus rendezvous=

x-htd: &htd
  image: htd-runtime:latest
  build:
    context: ..
    dockerfile: docker/runtime.Dockerfile
  init: true
  restart: on-failure
  depends_on: [router]
  environment:
    MUJOCO_GL: egl
  volumes:
    - checkpoints:/checkpoints:ro
    - recordings:/recordings

services:
  router:
    image: eclipse/zenoh:1.10.2  # the router of the zenoh version the project pins
    init: true
    restart: unless-stopped
    ports:
      # loopback only unless told: HTD_ROUTER_BIND=0.0.0.0 exposes the router to the network,
      # where nothing authenticates peers (anyone who reaches it can command the robot)
      - "${HTD_ROUTER_BIND:-127.0.0.1}:7447:7447/tcp"

  sim:
    <<: *htd
    command: ["run", "sim", "--profile", "${HTD_PROFILE:-eval}", "--name", "sim",
              "--set", "start_timeout_s=120",
              "--bus", "mode=client", "--bus", 'connect=["tcp/router:7447"]', "--bus", "rendezvous="]

  lbc:
    <<: *htd
    command: ["run", "lbc", "--profile", "${HTD_PROFILE:-eval}", "--name", "lbc",
              "--bus", "mode=client", "--bus", 'connect=["tcp/router:7447"]', "--bus", "rendezvous="]

  ik:
    <<: *htd
    command: ["run", "ik", "--profile", "${HTD_PROFILE:-eval}", "--name", "ik",
              "--bus", "mode=client", "--bus", 'connect=["tcp/router:7447"]', "--bus", "rendezvous="]

  retarget:
    <<: *htd
    command: ["run", "retarget", "--profile", "${HTD_PROFILE:-eval}", "--name", "retarget",
              "--bus", "mode=client", "--bus", 'connect=["tcp/router:7447"]', "--bus", "rendezvous="]

  policy:
    <<: *htd
    profiles: [eval]
    depends_on: [router, sim]
    command: ["run", "policy", "--profile", "eval", "--name", "policy",
              "--set", "checkpoint=${HTD_CHECKPOINT:-/checkpoints/latest}",
              "--set", "watch_dir=${HTD_CHECKPOINT:-/checkpoints/latest}",
              "--bus", "mode=client", "--bus", 'connect=["tcp/router:7447"]', "--bus", "rendezvous="]

  teleop:
    <<: *htd
    profiles: [teleop]
    depends_on: [router, sim]
    command: ["run", "teleop", "--profile", "collect", "--name", "teleop",
              "--bus", "mode=client", "--bus", 'connect=["tcp/router:7447"]', "--bus", "rendezvous="]

  recorder:
    <<: *htd
    profiles: [teleop]
    depends_on: [router, sim]
    command: ["run", "recorder", "--profile", "collect", "--name", "recorder",
              "--set", "out_dir=/recordings",
              "--bus", "mode=client", "--bus", 'connect=["tcp/router:7447"]', "--bus", "rendezvous="]

volumes:
  checkpoints:
    name: htd-checkpoints  # a fixed name, so the training container can mount it too
  recordings:
    name: htd-recordings
