# A Kubernetes Indexed Job: one pod per shard, each running benchmark/cluster/shard.sh with
# its JOB_COMPLETION_INDEX, writing into a shared volume; then merge with merge.sh (a second
# Job or by hand). `completions` and `parallelism` must both equal SHARDS.
#
#   kubectl apply -f benchmark/cluster/k8s-job.yaml
#   kubectl wait --for=condition=complete job/uavnav-bench --timeout=2h
#
# The image is built from this repository (benchmark/cluster/Dockerfile); the volume claim
# `uavnav-shared` holds the dataset and receives the results.
apiVersion: batch/v1
kind: Job
metadata:
  name: uavnav-bench
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: uavnav:latest
          command: ["bash", "/uavnav/benchmark/cluster/shard.sh"]
          env:
            - name: SHARDS
              value: "8"
            - name: RUN
              value: /shared/runs/matcher-default
            - name: DATASET
              value: /shared/data/default
            - name: MODEL
              value: matcher
            - name: EXTRA
              value: "--candidates 9"
            - name: THREADS
              value: "2"
            - name: UAVNAV
              value: /uavnav/target/release/uavnav
          resources:
            requests: {cpu: "2", memory: 8Gi}
            limits: {cpu: "2", memory: 8Gi}
          volumeMounts:
            - {name: shared, mountPath: /shared}
      volumes:
        - name: shared
          persistentVolumeClaim:
            claimName: uavnav-shared
