# The unsharded run after the Indexed Job: commits the sharded stage and runs the rest.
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
              mountPath: /recipe
      volumes:
        - name: recipe
          configMap:
            name: ott3r-recipe
