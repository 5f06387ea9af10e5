# One box: Prefect server + CPU worker + GPU worker sharing the artifact store.
#   docker compose -f docker/compose.yaml up -d
#   PREFECT_API_URL=http://localhost:4200/api make deploy     (pools, then prefect deploy --all)
#   prefect deployment run 'scan/zvec-scan' --param scan=/data/level2.laz --param out=/runs/level2 --watch
# Both images hold the code at /opt/zvec (ZVEC_REPO, where the deployments' pull step cds).
# Across machines, replace the `store` volume by a bucket: ZVEC_STORE=s3://bucket/zvec and
# PREFECT_LOCAL_STORAGE_PATH on a shared mount (or a Prefect result-storage block), plus the
# AWS_* credentials (FSSPEC_S3_ENDPOINT_URL for MinIO and other S3-compatible stores).
services:
  prefect-server:
    image: prefecthq/prefect:3.9.1-python3.11
    command: prefect server start --host 0.0.0.0
    environment:
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
    ports: ["4200:4200"]
    volumes: [prefect-db:/root/.prefect]

  worker-cpu:
    build: {context: .., dockerfile: docker/Dockerfile.cpu}
    depends_on: [prefect-server]
    environment: &worker_env
      PREFECT_API_URL: http://prefect-server:4200/api
      ZVEC_STORE: /store/artifacts
      PREFECT_LOCAL_STORAGE_PATH: /store/prefect-results
    volumes: &worker_volumes
      - store:/store
      - ${ZVEC_DATA:-./data}:/data
      - ${ZVEC_RUNS:-./runs}:/runs

  worker-gpu:
    build: {context: .., dockerfile: docker/Dockerfile.gpu}
    depends_on: [prefect-server]
    environment: *worker_env
    volumes:
      - store:/store
      - ${ZVEC_DATA:-./data}:/data
      - ${ZVEC_RUNS:-./runs}:/runs
      - ${HF_CACHE:-~/.cache/huggingface}:/root/.cache/huggingface
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

volumes:
  prefect-db:
  store:
