# Retrieval: one SQL run over the target and prior embeddings into retrievals/<run>/.
# A single-process Job of one unit: a restarted pod runs it again, or finds it done (the same
# inputs and SQL) and exits at once. Apply with `kubectl apply -f` once the stages before it have completed.
apiVersion: batch/v1
kind: Job
metadata:
  name: flowret-retrieve
  labels:
    app.kubernetes.io/name: flowret
    flowret/stage: retrieve
spec:
  completions: 1
  parallelism: 1
  backoffLimit: 3
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flowret
        flowret/stage: retrieve
    spec:
      restartPolicy: Never
      containers:
      - name: flowret
        image: flowret:latest
        command: ["flowret"]
        args:
        - "retrieve"
        - "--root"
        - "s3://flowret-data/droid"
        - "--target"
        - "target"
        - "--prior"
        - "droid"
        - "--run"
        - "droid-target"
        - "--delta"
        - "0.1"
        - "--method"
        - "flow"
        - "--threads"
        - "8"
        - "--json"
        envFrom:
        - secretRef:
            name: flowret-object-store   # AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION, ...
        # Peak 131 MiB at 10^5 prior frames and 284 MiB at 10^6 (`flowret bench pipeline`): it
        # grows with the prior (the scored prior is sorted for the cut), so size it for yours.
        resources:
          requests:
            cpu: "8"
            memory: 4Gi
          limits:
            memory: 8Gi
