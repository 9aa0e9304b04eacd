# The policy: one training run on the retrieval manifest (checkpointed every 100 steps), after
# the policy-samples Indexed Job prepared its samples with the same flags.
# A single-process Job: it checkpoints as it goes, so a restarted pod resumes where the last
# one stopped. Apply with `kubectl apply -f` once the stages before it have completed.
apiVersion: batch/v1
kind: Job
metadata:
  name: flowret-train-policy
  labels:
    app.kubernetes.io/name: flowret
    flowret/stage: train-policy
spec:
  completions: 1
  parallelism: 1
  backoffLimit: 3
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flowret
        flowret/stage: train-policy
    spec:
      restartPolicy: Never
      containers:
      - name: flowret
        image: flowret:latest
        command: ["flowret"]
        args:
        - "train-policy"
        - "--root"
        - "s3://flowret-data/droid"
        - "--manifest"
        - "droid-target"
        - "--steps"
        - "20000"
        - "--threads"
        - "8"
        - "--json"
        envFrom:
        - secretRef:
            name: flowret-object-store   # AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION, ...
        # The sample buffer is bounded (--buffer-mib, 512 by default) whatever the manifest's
        # size; the sample preparation alone measured 382 MiB at 10^6 frames (`flowret bench
        # pipeline`).
        resources:
          requests:
            cpu: "8"
            memory: 2Gi
          limits:
            memory: 4Gi
