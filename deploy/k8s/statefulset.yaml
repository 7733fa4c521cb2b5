# gpmpc-server replicas. Each replica owns the sessions created on it and their data, on its
# own volume (volumeClaimTemplates: data-gpmpc-0, data-gpmpc-1, ...), mounted at /var/lib/gpmpc.
# Today the server keeps sessions in memory only (durability is issue 5): the volume is where
# its snapshots and transition logs will go, and it outlives pod restarts and rescheduling.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: gpmpc
  labels:
    app.kubernetes.io/name: gpmpc
    app.kubernetes.io/component: planner
spec:
  serviceName: gpmpc-headless
  replicas: 2
  # Replicas are independent (no quorum): start and stop them together.
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: gpmpc
  updateStrategy:
    type: RollingUpdate
  persistentVolumeClaimRetentionPolicy:
    whenDeleted: Retain
    whenScaled: Retain
  template:
    metadata:
      labels:
        app.kubernetes.io/name: gpmpc
        app.kubernetes.io/component: planner
    spec:
      # SIGTERM: the server stops accepting, finishes in-flight calls and stops its trainers.
      terminationGracePeriodSeconds: 30
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: gpmpc-server
          # Built from deploy/Dockerfile; push it to your registry and name it here.
          image: gpmpc-server:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["--config", "/etc/gpmpc/server.toml"]
          env:
            - name: RUST_LOG
              value: info
            # Bearer tokens (comma-separated) from a Secret, when one exists:
            #   kubectl create secret generic gpmpc-tokens --from-literal=tokens=<token>
            - name: GPMPC_TOKENS
              valueFrom:
                secretKeyRef:
                  name: gpmpc-tokens
                  key: tokens
                  optional: true
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          # grpc.health.v1 probes (Kubernetes >= 1.27 native gRPC probes): "" is the
          # server's overall health, gpmpc.v1.Planner the planning service.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 30
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            grpc:
              port: 50051
              service: gpmpc.v1.Planner
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          # One plan at the default configuration keeps both CPUs busy for 40-55 ms; the
          # trainers share them. Memory: each session's replay buffer (a Pendulum
          # transition is a few tens of bytes; up to 1,000,000 kept) and its networks.
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/gpmpc
              readOnly: true
            - name: data
              mountPath: /var/lib/gpmpc
      volumes:
        - name: config
          configMap:
            name: gpmpc-config
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: gpmpc
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
