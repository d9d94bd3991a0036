# slipgrip: one service per process, on the host network (every endpoint is on
# 127.0.0.1). Profiles: `sim` (the simulated rig, hosting the simulated force
# board and motor drive on two loopback CAN buses) and `real` (camera on
# /dev/video0, force sensor and drive on SocketCAN can0). The router and the
# estimator, controller and recorder run in both.
#
#   docker-compose --profile sim up          # or, without Docker:
#   slipgrip up --profile sim                # the same services as local processes
#
# `slipgrip up` reads this file: it replaces `python -m MODULE` by the running
# interpreter, starts the router and the CAN buses on free loopback ports (and
# puts their addresses in the commands in place of the ones below), gives every
# service its own --rig and --connect, and starts a service once what it
# depends_on is up. The labels tell it what a service is:
#   slipgrip.role: router | can-bus | service (declares slipgrip/<rig>/alive/<name>)
#   slipgrip.name: the service name of its liveliness token (and of `slipgrip up NAME`)
#   slipgrip.can-channel: the python-can channel a can-bus serves
# Every service has `restart: on-failure`, which `slipgrip up` applies as compose
# does once all are up (back-off 0.5 s doubling to 8 s; at most 5 restarts within
# 60 s, or N for on-failure:N; see services/supervision.py); a can-bus runs inside
# `slipgrip up` and is not restarted.
# The simulated rig holds its scenario clock (--start-on-query): on a busy machine
# the services come up in 5-25 s, and a load started with the rig would come
# before the tare and the start-up grip. `slipgrip up` starts it as `slipgrip
# scenario` does: once the start-up grip has settled and the estimator has a new
# template, it queries sim/start (under docker-compose, query sim/start yourself).
# Access control (docs/security.md): every process authenticates to zenoh with
# the rig's credentials file, mounted read-only at /run/slipgrip from the state
# directory (~/.local/state/slipgrip/<rig>/zenoh-credentials, mode 0600: make it
# once with `python -m common.access --rig rig0` or `slipgrip up`), as the identity
# of its --zenoh-user; the router and listening services refuse anyone else and
# enforce the access-control lists. `slipgrip up` gives its own --credentials (the
# same file) and --zenoh-user in place of the ones below.
# This file ships inside the slipgrip package (services/compose.yaml, read by
# `slipgrip up` with PyYAML); the repository's top-level compose.yaml is a
# symlink to it, so that `build: .` and `./recordings` are the repository's.
version: "3.9"

services:
  router:
    image: slipgrip:dev
    build: .
    network_mode: host
    volumes:
      - ${HOME}/.local/state/slipgrip/${SLIPGRIP_RIG:-rig0}:/run/slipgrip:ro
    restart: on-failure
    command: python -m common.transport --listen tcp/127.0.0.1:7447 --credentials /run/slipgrip/zenoh-credentials
    labels:
      slipgrip.role: router

  can-force:
    image: slipgrip:dev
    build: .
    network_mode: host
    restart: on-failure
    profiles: [sim]
    command: python -m can_remote -i virtual -c 0 -H 127.0.0.1 -p 54701
    labels:
      slipgrip.role: can-bus
      slipgrip.can-channel: ws://127.0.0.1:54701/

  can-motor:
    image: slipgrip:dev
    build: .
    network_mode: host
    restart: on-failure
    profiles: [sim]
    command: python -m can_remote -i virtual -c 0 -H 127.0.0.1 -p 54702
    labels:
      slipgrip.role: can-bus
      slipgrip.can-channel: ws://127.0.0.1:54702/

  recorder:  # early, so that it hears the others from their start
    image: slipgrip:dev
    build: .
    network_mode: host
    restart: on-failure
    working_dir: /data
    volumes:
      - ./recordings:/data
    command: >-
      python -m services.recorder --rig ${SLIPGRIP_RIG:-rig0} --connect tcp/127.0.0.1:7447
      -o ${SLIPGRIP_RECORDING:-slipgrip.mcap}
    labels:
      slipgrip.role: service
      slipgrip.name: recorder
    depends_on: [router]

  sim:
    image: slipgrip:dev
    build: .
    network_mode: host
    volumes:
      - ${HOME}/.local/state/slipgrip/${SLIPGRIP_RIG:-rig0}:/run/slipgrip:ro
    restart: on-failure
    profiles: [sim]
    command: >-
      python -m services.sim --rig ${SLIPGRIP_RIG:-rig0} --connect tcp/127.0.0.1:7447
      --credentials /run/slipgrip/zenoh-credentials --zenoh-user sim
      --scenario ${SLIPGRIP_SCENARIO:-demo} --devices can --start-on-query
      --force-can-interface remote --force-can-channel ws://127.0.0.1:54701/
      --motor-can-interface remote --motor-can-channel ws://127.0.0.1:54702/
    labels:
      slipgrip.role: service
      slipgrip.name: sim
    depends_on: [router, can-force, can-motor]

  camera-sim:
    image: slipgrip:dev
    build: .
    network_mode: host
    volumes:
      - ${HOME}/.local/state/slipgrip/${SLIPGRIP_RIG:-rig0}:/run/slipgrip:ro
    restart: on-failure
    profiles: [sim]
    command: >-
      python -m services.camera --rig ${SLIPGRIP_RIG:-rig0} --connect tcp/127.0.0.1:7447
      --credentials /run/slipgrip/zenoh-credentials --zenoh-user camera
      --source sim
    labels:
      slipgrip.role: service
      slipgrip.name: camera
    depends_on: [router, sim]

  camera-real:
    image: slipgrip:dev
    build: .
    network_mode: host
    volumes:
      - ${HOME}/.local/state/slipgrip/${SLIPGRIP_RIG:-rig0}:/run/slipgrip:ro
    restart: on-failure
    profiles: [real]
    command: >-
      python -m services.camera --rig ${SLIPGRIP_RIG:-rig0} --connect tcp/127.0.0.1:7447
      --credentials /run/slipgrip/zenoh-credentials --zenoh-user camera
      --source opencv --device ${SLIPGRIP_CAMERA:-0}
    devices:
      - /dev/video0:/dev/video0
    labels:
      slipgrip.role: service
      slipgrip.name: camera
    depends_on: [router]

  force-sim:
    image: slipgrip:dev
    build: .
    network_mode: host
    volumes:
      - ${HOME}/.local/state/slipgrip/${SLIPGRIP_RIG:-rig0}:/run/slipgrip:ro
    profiles: [sim]
    restart: on-failure
    command: >-
      python -m services.force --rig ${SLIPGRIP_RIG:-rig0} --connect tcp/127.0.0.1:7447
      --credentials /run/slipgrip/zenoh-credentials --zenoh-user force
      --can-interface remote --can-channel ws://127.0.0.1:54701/
    labels:
      slipgrip.role: service
      slipgrip.name: force
    depends_on: [router, can-force, sim]

  force-real:
    image: slipgrip:dev
    build: .
    network_mode: host
    volumes:
      - ${HOME}/.local/state/slipgrip/${SLIPGRIP_RIG:-rig0}:/run/slipgrip:ro
    profiles: [real]
    restart: on-failure
    command: >-
      python -m services.force --rig ${SLIPGRIP_RIG:-rig0} --connect tcp/127.0.0.1:7447
      --credentials /run/slipgrip/zenoh-credentials --zenoh-user force
      --can-interface socketcan --can-channel can0 --drive-node-id 1
    labels:
      slipgrip.role: service
      slipgrip.name: force
    depends_on: [router]

  motor-sim:
    image: slipgrip:dev
    build: .
    network_mode: host
    volumes:
      - ${HOME}/.local/state/slipgrip/${SLIPGRIP_RIG:-rig0}:/run/slipgrip:ro
    profiles: [sim]
    restart: on-failure
    command: >-
      python -m services.motor --rig ${SLIPGRIP_RIG:-rig0} --connect tcp/127.0.0.1:7447
      --credentials /run/slipgrip/zenoh-credentials --zenoh-user motor
      --can-interface remote --can-channel ws://127.0.0.1:54702/
    labels:
      slipgrip.role: service
      slipgrip.name: motor
    depends_on: [router, can-motor, sim, force-sim]  # the tare before the gripper moves

  motor-real:
    image: slipgrip:dev
    build: .
    network_mode: host
    volumes:
      - ${HOME}/.local/state/slipgrip/${SLIPGRIP_RIG:-rig0}:/run/slipgrip:ro
    profiles: [real]
    restart: on-failure
    command: >-
      python -m services.motor --rig ${SLIPGRIP_RIG:-rig0} --connect tcp/127.0.0.1:7447
      --credentials /run/slipgrip/zenoh-credentials --zenoh-user motor
      --can-interface socketcan --can-channel can0
    labels:
      slipgrip.role: service
      slipgrip.name: motor
    depends_on: [router, force-real]  # the tare before the gripper moves

  estimator:
    image: slipgrip:dev
    build: .
    network_mode: host
    volumes:
      - ${HOME}/.local/state/slipgrip/${SLIPGRIP_RIG:-rig0}:/run/slipgrip:ro
    restart: on-failure
    command: python -m services.estimator --rig ${SLIPGRIP_RIG:-rig0} --connect tcp/127.0.0.1:7447
      --credentials /run/slipgrip/zenoh-credentials --zenoh-user estimator
    labels:
      slipgrip.role: service
      slipgrip.name: estimator
    depends_on: [router]

  controller:
    image: slipgrip:dev
    build: .
    network_mode: host
    volumes:
      - ${HOME}/.local/state/slipgrip/${SLIPGRIP_RIG:-rig0}:/run/slipgrip:ro
    restart: on-failure
    # the demo's law and start-up grip (services/sim/scenarios/demo.toml [controller]): the
    # controller's own defaults (paper law, 1 N) let the object slip at the first load step
    command: >-
      python -m services.controller --rig ${SLIPGRIP_RIG:-rig0} --connect tcp/127.0.0.1:7447
      --credentials /run/slipgrip/zenoh-credentials --zenoh-user controller
      --law feedforward --gain 0.5 --phi-target 0.2 --initial-grip-force-n 5.0
      --load-lead-ms 30
    labels:
      slipgrip.role: service
      slipgrip.name: controller
    depends_on: [router]
