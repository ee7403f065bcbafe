# omgs on a Ray cluster: the omgs server image (../../Dockerfile) plus Ray. One image for every node: the head runs
# `ray start --head` and omgs-server --engine ray (the front), the workers run `ray start --address ...` and host
# the engine actors (they import omgs_engine, so they need the same omgs and torch as the front).
#   docker build --target cpu -t omgs:cpu ../..  &&  docker build -t omgs-ray:cpu .
#   docker build --target gpu -t omgs:gpu ../..  &&  docker build --build-arg BASE=omgs:gpu -t omgs-ray:gpu .
# "ray[default]" (dashboard and its agent) rather than the core package of the omgs[ray] extra: KubeRay's probes
# ask the dashboard agent for the node's health.
ARG BASE=omgs:cpu
FROM ${BASE}
WORKDIR /opt/omgs
RUN pip install ".[ray]" "ray[default]>=2.9,<3"
# the workers have no HTTP server: the base image's health check is the front's (set per service in compose / k8s)
HEALTHCHECK NONE
