# Embeddings with the latest motion VAE: one unit per flows file.
# An Indexed Job: pod i runs the units at positions i, i + 64, i + 128, ... of the sorted
# unit list. A pod that is killed and restarted redoes only its unfinished units; a restarted
# pod beside its still-running predecessor finds the units the other finished and skips them
# (ledger records are committed with a conditional put). Apply with `kubectl apply -f`.
apiVersion: batch/v1
kind: Job
metadata:
  name: flowret-embed
  labels:
    app.kubernetes.io/name: flowret
    flowret/stage: embed
spec:
  completionMode: Indexed
  completions: 64
  parallelism: 64
  backoffLimitPerIndex: 3
  maxFailedIndexes: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flowret
        flowret/stage: embed
    spec:
      restartPolicy: Never
      containers:
      - name: flowret
        image: flowret:latest
        command: ["flowret"]
        args:
        - "embed"
        - "--root"
        - "s3://flowret-data/droid"
        - "--dataset"
        - "droid"
        - "--threads"
        - "2"
        - "--json"
        env:
        # Kubernetes sets JOB_COMPLETION_INDEX only; flowret needs the count too and stops
        # with an error without it. Keep it equal to spec.completions.
        - name: JOB_COMPLETION_COUNT
          value: "64"
        envFrom:
        - secretRef:
            name: flowret-object-store   # AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION, ...
        # Sized from `flowret bench pipeline` at 10^6 frames: peak 304 MiB with 2 threads,
        # 284 MiB at 10^5 (a unit's memory follows the unit, not the dataset).
        resources:
          requests:
            cpu: "2"
            memory: 512Mi
          limits:
            memory: 1Gi
