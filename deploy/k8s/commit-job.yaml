# The unsharded run after the Indexed Job: finds every part recorded, computes only what a
# failed index left undone, commits the sharded stage, and runs the rest of the recipe.
# Same image, recipe, workdir, Secret and volumes as deploy/k8s/shard-indexed-job.yaml (the
# fingerprint reads the same manifest and weights, so the shards' parts are reused).
apiVersion: batch/v1
kind: Job
metadata:
  name: ott3r-commit
spec:
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: ott3r
          image: ghcr.io/your-org/ott3r:latest
          env:
            - name: WORKDIR
              value: s3://your-bucket/ott3r/pi3-labels
          envFrom:
            - secretRef:
                name: ott3r-s3
          command: ["sh", "-c"]
          args:
            - ott3r --no-progress run /recipe/recipe.yaml --set "workdir=$WORKDIR" && ott3r status /recipe/recipe.yaml --set "workdir=$WORKDIR"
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
