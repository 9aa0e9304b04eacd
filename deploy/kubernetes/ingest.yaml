# Ingest: one unit per TFRecord shard of the source (DROID 1.0.1: 2,048 shards). The RLDS
# version folder is read from a volume (here a read-only PersistentVolumeClaim holding
# `droid/1.0.1/`, e.g. a bucket mounted by a CSI driver); the tables go to the s3:// root.
# An Indexed Job: pod i runs the units at positions i, i + 64, i + 128, ... of the sorted
# unit list. A pod that is killed and restarted redoes only its unfinished units; a restarted
# pod beside its still-running predecessor finds the units the other finished and skips them
# (ledger records are committed with a conditional put). Apply with `kubectl apply -f`.
apiVersion: batch/v1
kind: Job
metadata:
  name: flowret-ingest
  labels:
    app.kubernetes.io/name: flowret
    flowret/stage: ingest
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
        flowret/stage: ingest
    spec:
      restartPolicy: Never
      containers:
      - name: flowret
        image: flowret:latest
        command: ["flowret"]
        args:
        - "ingest"
        - "--root"
        - "s3://flowret-data/droid"
        - "--dataset"
        - "droid"
        - "--format"
        - "rlds"
        - "--threads"
        - "2"
        - "--json"
        - "/sources/droid/1.0.1"
        env:
        # Kubernetes sets JOB_COMPLETION_INDEX only; flowret needs the count too and stops
        # with an error without it. Keep it equal to spec.completions.
        - name: JOB_COMPLETION_COUNT
          value: "64"
        envFrom:
        - secretRef:
            name: flowret-object-store   # AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION, ...
        # Sized from `flowret bench pipeline` at 10^6 frames: peak 333 MiB with 2 threads,
        # the same at 10^5 (a unit's memory follows the unit, not the dataset).
        resources:
          requests:
            cpu: "2"
            memory: 512Mi
          limits:
            memory: 1Gi
        volumeMounts:
        - name: sources
          mountPath: /sources
          readOnly: true
      volumes:
      - name: sources
        persistentVolumeClaim:
          claimName: flowret-sources
          readOnly: true
