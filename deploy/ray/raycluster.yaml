# omgs on Kubernetes with KubeRay (operator >= 1.1, API ray.io/v1): a head pod running the Ray head and, beside it, the
# omgs front (omgs-server --engine ray); a GPU worker group whose pods host the sessions' engines, one GPU each.
# Kept correct by reading (like ../../Dockerfile); it is not applied by the tests. See docs/ray.md.
#   kubectl create secret generic omgs-secrets --from-literal=api-keys=KEY1,KEY2 \
#     --from-literal=ray-auth-token=$(python -c "import secrets; print(secrets.token_hex(32))")
#   kubectl apply -f raycluster.yaml
# Image: omgs-ray:gpu from ./Dockerfile (BASE=omgs:gpu), pushed to a registry the cluster can pull from.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: omgs-data
spec:
  accessModes: ["ReadWriteOnce"]  # only the front reads and writes it
  resources:
    requests:
      storage: 50Gi
---
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: omgs
spec:
  rayVersion: "2.61.0"  # the ray in the image
  headGroupSpec:
    rayStartParams:
      num-cpus: "0"  # no engine on the head: it holds the front and the cluster's control plane
      dashboard-host: "0.0.0.0"
    template:
      spec:
        containers:
          - name: ray-head
            image: registry.example.com/omgs-ray:gpu
            env:
              - name: RAY_AUTH_MODE
                value: token
              - name: RAY_AUTH_TOKEN
                valueFrom: {secretKeyRef: {name: omgs-secrets, key: ray-auth-token}}
            resources:
              requests: {cpu: "2", memory: 8Gi}
              limits: {cpu: "2", memory: 8Gi}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            volumeMounts:
              - {name: ray-tmp, mountPath: /tmp/ray}  # the node's sockets: the front connects through them
              - {name: shm, mountPath: /dev/shm}  # the object store: the front maps the checkpoint bytes
          - name: omgs-front  # a Ray driver on the head node; the engines are actors on the workers
            image: registry.example.com/omgs-ray:gpu
            command: ["sh", "-c", "until ray status --address 127.0.0.1:6379 >/dev/null 2>&1; do sleep 2; done; exec omgs-server --host 0.0.0.0 --port 8000 --data-dir /data"]
            env:
              - name: RAY_AUTH_MODE
                value: token
              - name: RAY_AUTH_TOKEN
                valueFrom: {secretKeyRef: {name: omgs-secrets, key: ray-auth-token}}
              - name: OMGS_API_KEYS
                valueFrom: {secretKeyRef: {name: omgs-secrets, key: api-keys}}
              - {name: OMGS_ENGINE, value: ray}
              - {name: OMGS_RAY_ADDRESS, value: "127.0.0.1:6379"}
              - {name: OMGS_DEVICE, value: cuda}  # each engine asks Ray for one GPU (OMGS_RAY_NUM_GPUS to change)
              - {name: OMGS_RAY_NUM_CPUS, value: "2"}
            ports:
              - {containerPort: 8000, name: omgs}
            readinessProbe:
              httpGet: {path: /healthz, port: 8000}
              periodSeconds: 10
            resources:
              requests: {cpu: "2", memory: 4Gi}
              limits: {cpu: "2", memory: 4Gi}
            volumeMounts:
              - {name: ray-tmp, mountPath: /tmp/ray}
              - {name: shm, mountPath: /dev/shm}
              - {name: omgs-data, mountPath: /data}
        volumes:
          - {name: ray-tmp, emptyDir: {}}
          - {name: shm, emptyDir: {medium: Memory, sizeLimit: 4Gi}}
          - {name: omgs-data, persistentVolumeClaim: {claimName: omgs-data}}
  workerGroupSpecs:
    - groupName: gpu
      replicas: 2
      minReplicas: 1
      maxReplicas: 8
      rayStartParams:
        num-gpus: "1"
      template:
        spec:
          containers:
            - name: ray-worker
              image: registry.example.com/omgs-ray:gpu
              env:
                - name: RAY_AUTH_MODE
                  value: token
                - name: RAY_AUTH_TOKEN
                  valueFrom: {secretKeyRef: {name: omgs-secrets, key: ray-auth-token}}
                - {name: OMGS_WEIGHTS_DIR, value: /weights}  # the engines load their weights on the worker
              resources:
                requests: {cpu: "4", memory: 24Gi, nvidia.com/gpu: "1"}
                limits: {cpu: "4", memory: 24Gi, nvidia.com/gpu: "1"}
              volumeMounts:
                - {name: shm, mountPath: /dev/shm}
                - {name: weights, mountPath: /weights, readOnly: true}
          volumes:
            - {name: shm, emptyDir: {medium: Memory, sizeLimit: 8Gi}}
            - {name: weights, persistentVolumeClaim: {claimName: omgs-weights, readOnly: true}}  # see `omgs weights`
---
apiVersion: v1
kind: Service
metadata:
  name: omgs
spec:
  selector:
    ray.io/cluster: omgs
    ray.io/node-type: head
  ports:
    - {name: omgs, port: 8000, targetPort: 8000}
