# A sharded `cbfd evaluate` on Kubernetes (docs/scaling.md): an Indexed Job whose
# pods each run one shard (`--shard auto/N` reads JOB_COMPLETION_INDEX), writing
# shard-K-of-N.json to a shared volume, then a Job that merges them.
#
#   kubectl apply -f deploy/k8s/evaluate.yaml          # the shards, and the volume
#   kubectl wait --for=condition=complete --timeout=24h job/cbfd-evaluate
#   kubectl apply -f deploy/k8s/merge.yaml             # evaluate.{md,json,png}
#
# `completions` and the N of `auto/N` must agree; the test tests/deploy.rs runs
# these commands with a tiny episode count.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: cbfd-results
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: cbfd-evaluate
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  backoffLimitPerIndex: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: cbfd:latest
          command: ["cbfd", "evaluate", "--config", "/opt/cbfd/config/water_vehicle.toml", "--episodes", "625000", "--seed", "1", "--shard", "auto/16", "--out", "/results"]
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: cbfd-results
