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
# Code: a worker runs the flows of the zvec it has installed (the repository of an editable
# install, or site-packages); set ZVEC_REPO on the worker to run another checkout.
name: zvec
prefect-version: 3.9.1

pull:
  # flows.steps.set_working_directory: $ZVEC_REPO if the worker sets it, else the folder of
  # the installed flows package (prefect.yaml has no default() filter: see flows/steps.py)
  - flows.steps.set_working_directory:
      directory: "{{ $ZVEC_REPO }}"

deployments:
  - name: zvec-scan
    description: Complete every parked vehicle of one garage scan; writes the run directory.
    entrypoint: flows/scan.py:scan_flow
    parameters:
      scan: /data/scan.laz
      out: /runs/scan
      config:
        fanout: gpu-pool
        deployment: complete-vehicles/zvec-complete-vehicles
      store: null
    work_pool:
      name: cpu
    schedules:
      - cron: "0 2 * * *"        # nightly at 02:00 — inactive until you switch it on
        timezone: UTC
        active: false
    tags: [zvec, scan]

  - name: zvec-complete-vehicles
    description: Complete a batch of canonical vehicles in one process (GPU worker; the
      model loads once per run, each vehicle is its own task and fails alone).
    entrypoint: flows/scan.py:complete_vehicles_flow
    work_pool:
      name: gpu
    tags: [zvec, gpu]
