# A SafePicking training fleet beyond one machine. Apply in order:
#   kubectl apply -f deploy/k8s/
# The image safepicking-runtime:latest (make images) must be in a registry
# the cluster pulls from: retag and push it, and set `image:` below.
apiVersion: v1
kind: Namespace
metadata:
  name: safepicking
