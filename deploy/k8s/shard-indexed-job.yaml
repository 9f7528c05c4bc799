# One stage of a recipe spread over a Kubernetes Indexed Job, against one S3 workdir.
#
#   kubectl create configmap ott3r-recipe --from-file=recipe.yaml=recipes/pi3-labels.yaml
#   kubectl create secret generic ott3r-s3 --from-literal=AWS_ACCESS_KEY_ID=... \
#       --from-literal=AWS_SECRET_ACCESS_KEY=... --from-literal=AWS_REGION=...
#   # the stages upstream of STAGE, once, unsharded (any machine with the same workdir):
#   ott3r run recipes/pi3-labels.yaml --set workdir=s3://your-bucket/ott3r/pi3-labels \
#       --only ingest --only distill --only sample
#   kubectl apply -f deploy/k8s/shard-indexed-job.yaml
#   kubectl wait --for=condition=complete job/ott3r-shard --timeout=24h
#   kubectl apply -f deploy/k8s/commit-job.yaml
#
# Pod i (JOB_COMPLETION_INDEX, set by Kubernetes in Indexed mode: 0 .. completions-1)
# computes the parts with index mod SHARDS = i and records them; none commits. Keep
# `completions` and SHARDS equal (`parallelism` may be lower: fewer GPUs at once). A pod
# that fails is retried for its index (backoffLimitPerIndex, Kubernetes >= 1.29) and skips
# the parts it already recorded. The image needs the `ott3r` binary; credentials come from
# the Secret `ott3r-s3` (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION, and
# AWS_ENDPOINT plus AWS_ALLOW_HTTP=true for a non-AWS S3 over plain HTTP).
#
# Paths: the recipe's relative paths resolve against its folder, /recipe, so the
# placeholders `../data/...` and `../weights/...` of recipes/*.yaml are /data and /weights
# here. The recipe is mounted with `subPath` on purpose: a whole ConfigMap volume is a
# symlink farm (/recipe/..data/...), and ott3r resolves relative paths against the real
# folder of the recipe, one level deeper than /recipe. Every pod reads the same files (the
# manifest CSV and the weights are part of the stage's fingerprint), so they come from one
# shared, read-only volume (here the PVC `ott3r-inputs`, with data/ and weights/ in it).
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
              value: "16"                      # = completions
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
              mountPath: /recipe/recipe.yaml
              subPath: recipe.yaml
            - name: inputs
              mountPath: /data
              subPath: data
              readOnly: true
            - name: inputs
              mountPath: /weights
              subPath: weights
              readOnly: true
      volumes:
        - name: recipe
          configMap:
            name: ott3r-recipe
        - name: inputs
          persistentVolumeClaim:
            claimName: ott3r-inputs
            readOnly: true
