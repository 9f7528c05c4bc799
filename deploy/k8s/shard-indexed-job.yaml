# One stage of a recipe spread over a Kubernetes Indexed Job, against one S3 workdir.
#
#   kubectl apply -f deploy/k8s/shard-indexed-job.yaml
#   kubectl wait --for=condition=complete job/ott3r-shard --timeout=24h
#   kubectl apply -f deploy/k8s/commit-job.yaml
#
# Pod i (JOB_COMPLETION_INDEX) computes the parts with index mod 16 = i; none commits. A pod
# that fails is retried by Kubernetes and skips what it already recorded. Keep `completions`,
# `parallelism` and SHARDS equal. The image needs the `ott3r` binary and the recipe (here in
# a ConfigMap `ott3r-recipe`); credentials come from the Secret `ott3r-s3` (AWS_ACCESS_KEY_ID,
# AWS_SECRET_ACCESS_KEY, and AWS_ENDPOINT for a non-AWS S3).
apiVersion: batch/v1
kind: Job
metadata:
  name: ott3r-shard
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: ott3r
          image: ghcr.io/your-org/ott3r:latest   # your build of this repository
          env:
            - name: SHARDS
              value: "16"
            - name: STAGE
              value: teacher
            - name: WORKDIR
              value: s3://your-bucket/ott3r/pi3-labels
          envFrom:
            - secretRef:
                name: ott3r-s3
          command: ["sh", "-c"]
          args:
            - exec ott3r --no-progress run /recipe/recipe.yaml --set "workdir=$WORKDIR" --only "$STAGE" --shard "$JOB_COMPLETION_INDEX/$SHARDS"
          resources:
            limits:
              nvidia.com/gpu: 1
          volumeMounts:
            - name: recipe
              mountPath: /recipe
      volumes:
        - name: recipe
          configMap:
            name: ott3r-recipe
