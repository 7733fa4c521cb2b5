# The server's configuration (the format of deploy/server.toml), mounted at /etc/gpmpc.
# tests/tests/deploy.rs extracts server.toml from here and starts gpmpc-server with it.
apiVersion: v1
kind: ConfigMap
metadata:
  name: gpmpc-config
  labels:
    app.kubernetes.io/name: gpmpc
    app.kubernetes.io/component: planner
data:
  server.toml: |
    # In a pod the server must listen on every address (probes and the Services reach the pod IP).
    listen = "0.0.0.0:50051"
    plan_threads = 2              # = the container's CPU limit: one plan uses both threads
    # The replica's own volume (the StatefulSet's claim "data"): sessions survive a restart.
    data_dir = "/var/lib/gpmpc"

    [limits]
    # A 2-CPU replica serves about 20 plans/s at the default Pendulum configuration
    # (docs/scaling.md): a handful of sessions, not the library default of 64.
    max_sessions = 8
    max_observation_dim = 1024
    max_action_dim = 256
    max_replay_capacity = 2000000
    max_message_bytes = 1048576
    lockstep_wait_limit = 600
