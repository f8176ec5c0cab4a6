# Overlay: actors on this host send transitions to the replay service, and
# the learner sends parameters to the actors, through iceoryx2 shared memory
# instead of gRPC:
#   docker-compose -f docker-compose.yml -f docker-compose.shm.yml up -d --scale actor=4
# The replay service's IPC namespace (its /dev/shm) and process namespace
# are shared with the learner and the actors, and iceoryx2's service
# directory (/tmp/iceoryx2) is a shared volume. Each actor's shared-memory
# writer takes about 12 MB of /dev/shm.
version: "2.4"

services:
  replay:
    ipc: shareable
    shm_size: 1gb
    environment:
      SAFEPICKING_TRANSPORT: shm
    volumes:
      - iceoryx2:/tmp/iceoryx2
  learner:
    ipc: "service:replay"
    pid: "service:replay"
    environment:
      SAFEPICKING_TRANSPORT: shm
    volumes:
      - iceoryx2:/tmp/iceoryx2
  actor:
    ipc: "service:replay"
    pid: "service:replay"
    environment:
      SAFEPICKING_TRANSPORT: shm
    volumes:
      - iceoryx2:/tmp/iceoryx2

volumes:
  iceoryx2:
