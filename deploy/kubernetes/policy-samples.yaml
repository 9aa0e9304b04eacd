# The policy samples of a retrieval manifest (image, flow and action chunk of every target and
# retrieved frame), prepared before one training process: one unit per frames file the
# manifest names. Their flags (--image-side, --flow-side, --chunk, --camera, --target-share)
# must be the training run's: `flowret train-policy` with the same flags finds every unit done.
# An Indexed Job: pod i runs the units at positions i, i + 64, i + 128, ... of the sorted
# unit list. A pod that is killed and restarted redoes only its unfinished units; a restarted
# pod beside its still-running predecessor finds the units the other finished and skips them
# (ledger records are committed with a conditional put). Apply with `kubectl apply -f`.
apiVersion: batch/v1
kind: Job
metadata:
  name: flowret-policy-samples
  labels:
    app.kubernetes.io/name: flowret
    flowret/stage: policy-samples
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
        flowret/stage: policy-samples
    spec:
      restartPolicy: Never
      containers:
      - name: flowret
        image: flowret:latest
        command: ["flowret"]
        args:
        - "policy-samples"
        - "--root"
        - "s3://flowret-data/droid"
        - "--manifest"
        - "droid-target"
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
        # Sized from `flowret bench pipeline` at 10^6 frames: peak 382 MiB with 2 threads,
        # 378 MiB at 10^5 (a unit's memory follows the unit, not the dataset).
        resources:
          requests:
            cpu: "2"
            memory: 1Gi
          limits:
            memory: 2Gi
