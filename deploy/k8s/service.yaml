# Two Services over the StatefulSet's pods:
#  - gpmpc-headless: the StatefulSet's governing Service; gives every replica a stable DNS name
#    (gpmpc-0.gpmpc-headless.<ns>.svc) for session-affine routing (docs/scaling.md);
#  - gpmpc: one ClusterIP for controllers. Sessions live on one replica, so with more than one
#    replica a controller must reach the replica that holds its session: use the per-pod names
#    or a session-affine proxy in front (docs/scaling.md). With replicas: 1 this is all it takes.
apiVersion: v1
kind: Service
metadata:
  name: gpmpc-headless
  labels:
    app.kubernetes.io/name: gpmpc
    app.kubernetes.io/component: planner
spec:
  clusterIP: None
  # Name every replica in DNS even before it is ready (a router keeps its own health view).
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: gpmpc
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
---
apiVersion: v1
kind: Service
metadata:
  name: gpmpc
  labels:
    app.kubernetes.io/name: gpmpc
    app.kubernetes.io/component: planner
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: gpmpc
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
