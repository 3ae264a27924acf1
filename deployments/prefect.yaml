# mitk pipeline deployments: the work-pool route (docs/operations.md).
#
# From the repository root, with a Prefect server running and PREFECT_API_URL set:
#   prefect work-pool create mitk --type process
#   MITK_STORE=/data/mitk-store MITK_INBOX=/data/mer/inbox \
#     prefect --no-prompt deploy --all --prefect-file deployments/prefect.yaml
#   prefect worker start --pool mitk          # on every machine that runs flows
#
# Paths are read from the environment at deploy time ({{ $VAR }}). The runner of each flow
# run comes from MITK_RUNNER / MITK_WORKERS in the worker's environment (default: threads;
# `dask://HOST:PORT` for a Dask cluster shared by the workers).
name: mitk
prefect-version: 3.9.4

build: null
push: null

# Flow runs start in the repository (installed with `pip install -e .`).
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $MITK_HOME }}"

deployments:
  - name: daily-downlink
    description: Process the day's MI downlink into the product store.
    entrypoint: flows/downlink.py:downlink_flow
    tags: [mitk, downlink]
    parameters:
      inbox: "{{ $MITK_INBOX }}"
      store: "{{ $MITK_STORE }}"
    schedules:
      - cron: "0 6 * * *"
        timezone: UTC
    concurrency_limit: 1
    work_pool:
      name: mitk

  - name: on-demand
    description: "Process an inbox now (what `mitk downlink INBOX` submits): -p inbox=DIR"
    entrypoint: flows/downlink.py:downlink_flow
    tags: [mitk, downlink]
    parameters:
      inbox: "{{ $MITK_INBOX }}"
      store: "{{ $MITK_STORE }}"
    work_pool:
      name: mitk

  - name: backfill
    description: "Reprocess a rover's sols: -p rover=opportunity -p sols=5100-5110 [-p force=true]"
    entrypoint: flows/backfill.py:backfill_flow
    tags: [mitk, backfill]
    parameters:
      store: "{{ $MITK_STORE }}"
    work_pool:
      name: mitk

  - name: reprocess-stack
    description: "Reprocess one stack from its raw copies: -p stack_id=..."
    entrypoint: flows/reprocess.py:reprocess_stack_flow
    tags: [mitk]
    parameters:
      store: "{{ $MITK_STORE }}"
    work_pool:
      name: mitk
