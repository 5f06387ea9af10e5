# ZVeC deployments. From the repository root:
#   prefect work-pool create cpu --type process
#   prefect work-pool create gpu --type process
#   prefect work-pool set-concurrency-limit gpu 1        # = number of GPUs on the GPU worker
#   prefect deploy --all --prefect-file deployments/prefect.yaml     (or: make deploy)
#   prefect worker start --pool cpu
#   prefect worker start --pool gpu --limit 1
# Trigger from CI:
#   prefect deployment run 'scan/zvec-scan' --param scan=/data/level2.laz --param out=/runs/level2
# Artifacts must be readable by every worker: set ZVEC_STORE (and PREFECT_LOCAL_STORAGE_PATH
# for Prefect's cache records) to a shared mount or an fsspec URL such as s3://bucket/zvec.
name: zvec
prefect-version: 3.9.1

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $ZVEC_REPO | default('/opt/zvec') }}"

deployments:
  - name: zvec-scan
    description: Complete every parked vehicle of one garage scan; writes the run directory.
    entrypoint: flows/scan.py:scan_flow
    parameters:
      scan: /data/scan.laz
      out: /runs/scan
      config:
        fanout: gpu-pool
        deployment: complete-instance/zvec-complete-instance
      store: null
    work_pool:
      name: cpu
    schedules:
      - cron: "0 2 * * *"        # nightly at 02:00 — inactive until you switch it on
        timezone: UTC
        active: false
    tags: [zvec, scan]

  - name: zvec-complete-instance
    description: Complete one canonical vehicle (GPU worker).
    entrypoint: flows/scan.py:complete_instance_flow
    work_pool:
      name: gpu
    concurrency_limit: 1
    tags: [zvec, gpu]
