# A 10-vehicle V given by shape, flown on ten sitl_mock vehicles over UDP:
#   sitl-mock --count 10 --personality ardupilot      (UDP 5760, 5770, ..., 5850; system ids 1..10)
#   mavswarm analyze configs/v-10.yaml                (stability of the whole graph, every link's reliability)
#   mavswarm fly configs/v-10.yaml
# The leader's velocity, the stability, wireless and bridge settings come from mock.yaml and the paper's
# scenario under it; `shape:` replaces the paper's explicit followers (see docs/user-guide.md, "Formations
# by shape").
extends: mock.yaml
name: v-10
description: >-
  Ten UAVs in a V behind the leader (30 degree half-angle), 6 m apart, in the paper's sparsest
  interferer field (0.01 /m^2), where the follower links meet the 90 % reliability rule up to 8.81 m.

bridge:
  formation_layer_m: 0        # 6 m between slots: one height (mock.yaml staggers the paper's 1.41-m slots)
formation:
  shape: v                  # triangle | line | v | grid | ring
  count: 10                 # vehicles, the leader included: followers 2 .. 10
  spacing_m: 6.0            # the smallest distance between two vehicles (room for the assembly's paths too)
  heading_deg: 0            # the V points along the leader's velocity ([5, 5] m/s: north-east)
  gains: {a: 1.0, b: 1.0, a_hat: 1.5, b_hat: 1.5}   # Table I, for every follower
  # nearest_neighbours: 1   # each follower listens to the leader and its nearest other follower
  # neighbours: {4: [2]}    # or name a follower's neighbours yourself

wireless:
  # 6 m follower links meet the 90 % target at 0.01 /m^2 (0.96) but not at the paper's 0.05 and 0.1
  # (largest spacing 3.94 m and 2.79 m): `mavswarm analyze` with those densities names the weakest link.
  interferer_densities_per_m2: [1.0e-2]

vehicles:
  leader: {connection: "udpout:127.0.0.1:5760", system_id: 1}
  followers:
    - {id: 2, connection: "udpout:127.0.0.1:5770", system_id: 2}
    - {id: 3, connection: "udpout:127.0.0.1:5780", system_id: 3}
    - {id: 4, connection: "udpout:127.0.0.1:5790", system_id: 4}
    - {id: 5, connection: "udpout:127.0.0.1:5800", system_id: 5}
    - {id: 6, connection: "udpout:127.0.0.1:5810", system_id: 6}
    - {id: 7, connection: "udpout:127.0.0.1:5820", system_id: 7}
    - {id: 8, connection: "udpout:127.0.0.1:5830", system_id: 8}
    - {id: 9, connection: "udpout:127.0.0.1:5840", system_id: 9}
    - {id: 10, connection: "udpout:127.0.0.1:5850", system_id: 10}
