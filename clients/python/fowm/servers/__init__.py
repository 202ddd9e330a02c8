"""Where fowm envs are served from Python: `gym_server` serves any gymnasium env over the fowm
wire protocol (`python -m fowm.servers.gym_server`), `local_server` runs a fowm-server (or the
xArm twin) as a child process, and `embedded` is the per-process default server `fowm.make`
uses without an endpoint."""
