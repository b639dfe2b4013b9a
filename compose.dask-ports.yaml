# Publish the Dask scheduler (8786) and its dashboard (8787) on this host's loopback only,
# for `tetrapipe build --runner dask --dask-address tcp://127.0.0.1:8786` run on the host:
#
#   docker compose --env-file docker/.env -f compose.yaml -f compose.dask-ports.yaml --profile dask up -d
#
# A Dask scheduler runs any pickled function a client sends: never publish it on another
# interface. The host's build must allow the address: TETRAPIPE_DASK_ALLOW=127.0.0.1:8786.
services:
  dask-scheduler:
    ports:
      - "127.0.0.1:8786:8786"
      - "127.0.0.1:8787:8787"
