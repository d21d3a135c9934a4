# Merges the shards of deploy/k8s/evaluate.yaml once that Job is complete; refuses
# (and fails) when a shard is missing, doubled or of another run.
apiVersion: batch/v1
kind: Job
metadata:
  name: cbfd-merge
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: cbfd:latest
          command: ["cbfd", "merge", "/results", "--out", "/results/merged"]
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: cbfd-results
