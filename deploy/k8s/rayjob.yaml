# One training run on Kubernetes with KubeRay (operator v1.5.1 or newer): the operator creates a Ray
# cluster from rayClusterSpec, submits `entrypoint` with `ray job submit` once the cluster is ready
# (the same command services/submit.py builds for the compose trainer), and deletes the cluster
# ttlSecondsAfterFinished after the job ends.
#
#   kubectl apply -f deploy/k8s/rayjob.yaml
#   kubectl get rayjob vgaifoso-train        # JOB STATUS becomes SUCCEEDED or FAILED
#   kubectl logs -l job-name=vgaifoso-train  # the submitter follows the job's logs
#
# The image is deploy/Dockerfile's, pushed where the cluster can pull it. The replay store is the
# embedded one (a Ray actor); docs/deployment.md shows how to point --replay at a Redis instead.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: vgaifoso-train
  labels:
    app.kubernetes.io/name: vgaifoso
spec:
  # Absolute paths: the job runs without an uploaded working dir, from the image's checkout in /app.
  # The exporter binds the head pod's own address (VGAIFOSO_POD_IP below; the job's shell expands it
  # on the head), on the cluster network, where podmonitor.yaml scrapes port 9400; no Service exposes it.
  entrypoint: >-
    vgaifoso train --config /app/configs/main.toml --algo vgaifo-so --env InvertedPendulum-v5
    --workers 4 --envs-per-worker 2 --metrics-host "$VGAIFOSO_POD_IP" --metrics-port 9400
    --out /app/runs/vgaifoso-train
  runtimeEnvYAML: |
    env_vars:
      MUJOCO_GL: egl
      PYOPENGL_PLATFORM: egl
      RAY_OVERRIDE_JOB_RUNTIME_ENV: "1"
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  submissionMode: K8sJobMode
  rayClusterSpec:
    # Must equal the Ray in the image, which deploy/Dockerfile pins to pyproject.toml's.
    rayVersion: "2.61.0"
    # Ray 2.61 authenticates nodes and clients with a shared token: the operator makes one (a Secret)
    # and gives it to every Ray container and to the submitter.
    authOptions:
      mode: token
    headGroupSpec:
      serviceType: ClusterIP
      rayStartParams:
        dashboard-host: "0.0.0.0"
        metrics-export-port: "8080"
        # the head runs the driver and the learners (num_cpus=0); rollout workers go to the worker group
        num-cpus: "0"
      template:
        metadata:
          labels:
            app.kubernetes.io/name: vgaifoso
        spec:
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            fsGroup: 10001
          containers:
            - name: ray-head
              image: registry.example.com/vgaifoso:0.1.0
              securityContext:
                allowPrivilegeEscalation: false
                capabilities: {drop: [ALL]}
              env:
                # Ray's metrics port (8080) answers without the token, for podmonitor.yaml; it is
                # reachable inside the cluster network only (no Service exposes it).
                - {name: RAY_AUTH_SKIP_METRICS, value: "1"}
                # The address the exporter binds (the entrypoint's --metrics-host).
                - name: VGAIFOSO_POD_IP
                  valueFrom: {fieldRef: {fieldPath: status.podIP}}
              ports:
                - {name: gcs-server, containerPort: 6379}
                - {name: dashboard, containerPort: 8265}
                - {name: client, containerPort: 10001}
                - {name: metrics, containerPort: 8080}
                - {name: vgaifoso-metrics, containerPort: 9400}
              # requests = limits: Ray sizes itself from the limits
              resources:
                requests: {cpu: "4", memory: 16Gi}
                limits: {cpu: "4", memory: 16Gi}
              volumeMounts:
                - {name: shm, mountPath: /dev/shm}
                - {name: runs, mountPath: /app/runs}
          volumes:
            # Ray's object store lives in /dev/shm; a pod's default is 64 MB.
            - name: shm
              emptyDir: {medium: Memory, sizeLimit: 4Gi}
            # The run folder dies with the pod: use a PersistentVolumeClaim to keep it.
            - name: runs
              emptyDir: {}
    workerGroupSpecs:
      - groupName: rollout
        # 4 rollout workers of 1 CPU each (entrypoint --workers 4) fit on 2 pods of 2 CPUs
        replicas: 2
        minReplicas: 2
        maxReplicas: 8
        rayStartParams:
          metrics-export-port: "8080"
        template:
          metadata:
            labels:
              app.kubernetes.io/name: vgaifoso
          spec:
            securityContext:
              runAsNonRoot: true
              runAsUser: 10001
            containers:
              - name: ray-worker
                image: registry.example.com/vgaifoso:0.1.0
                securityContext:
                  allowPrivilegeEscalation: false
                  capabilities: {drop: [ALL]}
                env:
                  - {name: RAY_AUTH_SKIP_METRICS, value: "1"}
                ports:
                  - {name: metrics, containerPort: 8080}
                resources:
                  requests: {cpu: "2", memory: 4Gi}
                  limits: {cpu: "2", memory: 4Gi}
                volumeMounts:
                  - {name: shm, mountPath: /dev/shm}
            volumes:
              - name: shm
                emptyDir: {medium: Memory, sizeLimit: 2Gi}
