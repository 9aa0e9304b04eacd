# The motion VAE: one training run (checkpointed every 100 steps).
# A single-process Job: it checkpoints as it goes, so a restarted pod resumes where the last
# one stopped. Apply with `kubectl apply -f` once the stages before it have completed.
apiVersion: batch/v1
kind: Job
metadata:
  name: flowret-train-vae
  labels:
    app.kubernetes.io/name: flowret
    flowret/stage: train-vae
spec:
  completions: 1
  parallelism: 1
  backoffLimit: 3
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flowret
        flowret/stage: train-vae
    spec:
      restartPolicy: Never
      containers:
      - name: flowret
        image: flowret:latest
        command: ["flowret"]
        args:
        - "train-vae"
        - "--root"
        - "s3://flowret-data/droid"
        - "--dataset"
        - "droid"
        - "--steps"
        - "20000"
        - "--threads"
        - "8"
        - "--json"
        envFrom:
        - secretRef:
            name: flowret-object-store   # AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION, ...
        # Peak 762 MiB at 10^5 and 758 MiB at 10^6 frames (`flowret bench pipeline`): the
        # training buffer is bounded (--buffer-mib 512), whatever the dataset's size.
        resources:
          requests:
            cpu: "8"
            memory: 2Gi
          limits:
            memory: 4Gi
