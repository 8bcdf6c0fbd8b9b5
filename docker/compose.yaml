# The paper scenario (scenarios/paper-static.toml: robots 1, 2, 3) as containers:
# one Zenoh router, the plant, one service per robot.  One image (docker/Dockerfile);
# the command chooses the role.  Pick the CAN transport with a profile (docs/deploy.md):
#
#   udp        (any Docker host) CAN over the UDP-multicast fallback bus on the private
#              bridge network "formation": each container binds the bus to its eth0 and
#              its fixed address, multicast TTL 1 (one link, never routed off the bridge).
#                docker compose -f docker/compose.yaml --profile udp up
#   socketcan  (host with the vcan module) real SocketCAN: run docker/vcan-setup.sh up 1 2 3
#              on the host first; plant and robots join the host's network namespace
#              (network_mode: host), where vcan1..vcan3 live, so the services that share a
#              CAN channel share a network namespace; they reach the router through its
#              port published on the host's 127.0.0.1:7447.
#                sudo docker/vcan-setup.sh up 1 2 3
#                docker compose -f docker/compose.yaml --profile socketcan up
#
# Every Zenoh session is a client of the router (no peer links), multicast scouting is off
# (docker/router.json5, protocol/zenoh_config.py).  All processes share the host kernel's
# CLOCK_MONOTONIC, so "--epoch 0" gives them one clock.  Records, timing files: volume
# "results" at /data.  Only one profile at a time: both use team "paper-static".

x-formation: &formation
  image: formation:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true
  stop_signal: SIGINT
  stop_grace_period: 10s
  volumes:
    - results:/data

x-udp-robot: &udp-robot
  <<: *formation
  profiles: ["udp"]
  depends_on: [router, plant]
  restart: on-failure

x-vcan-robot: &vcan-robot
  <<: *formation
  profiles: ["socketcan"]
  network_mode: host
  depends_on: [router, plant-vcan]
  restart: on-failure

services:
  router:
    <<: *formation
    command: ["python", "-m", "protocol.zenoh_config", "router",
              "--config", "/app/docker/router.json5"]
    networks:
      formation:
        ipv4_address: 172.28.6.2
    ports:
      - "127.0.0.1:7447:7447"
    restart: unless-stopped

  # --- profile udp: CAN over the fallback bus on the bridge network ------------------------
  plant:
    <<: *formation
    profiles: ["udp"]
    depends_on: [router]
    restart: on-failure
    networks:
      formation:
        ipv4_address: 172.28.6.3
    command: ["formation", "plant", "scenarios/paper-static.toml", "--epoch", "0",
              "--team", "paper-static", "--out", "/data",
              "--zenoh-mode", "client", "--allow-remote", "--connect", "tcp/172.28.6.2:7447",
              "--can-interface", "formation_udp", "--can-ifname", "eth0",
              "--can-local-address", "172.28.6.3", "--can-ttl", "1"]

  robot1:
    <<: *udp-robot
    networks:
      formation:
        ipv4_address: 172.28.6.11
    command: ["formation", "robot", "scenarios/paper-static.toml", "--id", "1", "--epoch", "0",
              "--team", "paper-static", "--out", "/data",
              "--zenoh-mode", "client", "--allow-remote", "--connect", "tcp/172.28.6.2:7447",
              "--can-interface", "formation_udp", "--can-ifname", "eth0",
              "--can-local-address", "172.28.6.11", "--can-ttl", "1"]

  robot2:
    <<: *udp-robot
    networks:
      formation:
        ipv4_address: 172.28.6.12
    command: ["formation", "robot", "scenarios/paper-static.toml", "--id", "2", "--epoch", "0",
              "--team", "paper-static", "--out", "/data",
              "--zenoh-mode", "client", "--allow-remote", "--connect", "tcp/172.28.6.2:7447",
              "--can-interface", "formation_udp", "--can-ifname", "eth0",
              "--can-local-address", "172.28.6.12", "--can-ttl", "1"]

  robot3:
    <<: *udp-robot
    networks:
      formation:
        ipv4_address: 172.28.6.13
    command: ["formation", "robot", "scenarios/paper-static.toml", "--id", "3", "--epoch", "0",
              "--team", "paper-static", "--out", "/data",
              "--zenoh-mode", "client", "--allow-remote", "--connect", "tcp/172.28.6.2:7447",
              "--can-interface", "formation_udp", "--can-ifname", "eth0",
              "--can-local-address", "172.28.6.13", "--can-ttl", "1"]

  # --- profile socketcan: vcan1..vcan3 of the host (docker/vcan-setup.sh) ------------------
  plant-vcan:
    <<: *formation
    profiles: ["socketcan"]
    network_mode: host
    depends_on: [router]
    restart: on-failure
    command: ["formation", "plant", "scenarios/paper-static.toml", "--epoch", "0",
              "--team", "paper-static", "--out", "/data",
              "--zenoh-mode", "client", "--connect", "tcp/127.0.0.1:7447",
              "--can-interface", "socketcan"]

  robot1-vcan:
    <<: *vcan-robot
    command: ["formation", "robot", "scenarios/paper-static.toml", "--id", "1", "--epoch", "0",
              "--team", "paper-static", "--out", "/data",
              "--zenoh-mode", "client", "--connect", "tcp/127.0.0.1:7447",
              "--can-interface", "socketcan"]

  robot2-vcan:
    <<: *vcan-robot
    command: ["formation", "robot", "scenarios/paper-static.toml", "--id", "2", "--epoch", "0",
              "--team", "paper-static", "--out", "/data",
              "--zenoh-mode", "client", "--connect", "tcp/127.0.0.1:7447",
              "--can-interface", "socketcan"]

  robot3-vcan:
    <<: *vcan-robot
    command: ["formation", "robot", "scenarios/paper-static.toml", "--id", "3", "--epoch", "0",
              "--team", "paper-static", "--out", "/data",
              "--zenoh-mode", "client", "--connect", "tcp/127.0.0.1:7447",
              "--can-interface", "socketcan"]

networks:
  formation:
    driver: bridge
    ipam:
      config:
        - subnet: 172.28.6.0/24

volumes:
  results:
