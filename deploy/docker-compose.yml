# A training fleet on one Docker host: the replay service, the learner, N
# actors (`docker-compose up -d --scale actor=4`), the evaluation actor, the
# policy server following the learner, and Prometheus scraping all of them.
# deploy/README.md says how to launch, scale, watch, stop and resume.
#
# Images: `make images` (safepicking-runtime, safepicking-prometheus; made
# locally, nothing is pulled). Experiment config: the file named by
# SAFEPICKING_EXPERIMENT (default ../config/train.toml, the local launcher's
# file) mounted at /config/experiment.toml. Actors send over gRPC; add
# docker-compose.shm.yml for iceoryx2 shared memory on one host.
version: "2.4"

x-safepicking: &safepicking
  image: ${SAFEPICKING_IMAGE:-safepicking-runtime:latest}
  restart: unless-stopped
  init: true
  stop_grace_period: 60s
  volumes:
    - ${SAFEPICKING_EXPERIMENT:-../config/train.toml}:/config/experiment.toml:ro
  environment: &env
    SAFEPICKING_CONFIG: /config/experiment.toml
    SAFEPICKING_TRANSPORT: ${SAFEPICKING_TRANSPORT:-grpc}
    SAFEPICKING_RUN_DIR: /data/run
    SAFEPICKING_LOG_FORMAT: ${SAFEPICKING_LOG_FORMAT:-text}
    SAFEPICKING_REPLAY: http://replay:50051
    SAFEPICKING_PARAMS: http://learner:50070
    RUST_LOG: ${RUST_LOG:-info}
    OMP_NUM_THREADS: ${OMP_NUM_THREADS:-1}

services:
  replay:
    <<: *safepicking
    command:
      - replay
      - serve
      - --experiment
      - /config/experiment.toml
      - --listen
      - 0.0.0.0:50051
      - --metrics-listen
      - 0.0.0.0:9101
      - --checkpoint-dir
      - /data/replay
    volumes:
      - ${SAFEPICKING_EXPERIMENT:-../config/train.toml}:/config/experiment.toml:ro
      - replay-checkpoints:/data/replay
    healthcheck:
      test: ["CMD", "safepicking", "probe", "http://127.0.0.1:9101/ready"]
      interval: 5s
      timeout: 5s
      retries: 5
      start_period: 60s

  learner:
    <<: *safepicking
    command: [learner]
    environment:
      <<: *env
      SAFEPICKING_PARAMS_LISTEN: 0.0.0.0:50070
      SAFEPICKING_METRICS_LISTEN: 0.0.0.0:9100
    volumes:
      - ${SAFEPICKING_EXPERIMENT:-../config/train.toml}:/config/experiment.toml:ro
      - run:/data/run
    depends_on:
      replay:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "safepicking", "probe", "http://127.0.0.1:9100/ready"]
      interval: 5s
      timeout: 5s
      retries: 5
      start_period: 60s

  actor:
    <<: *safepicking
    command: [actor, --id, auto]
    environment:
      <<: *env
      SAFEPICKING_ACTOR_METRICS_LISTEN: 0.0.0.0:9104
    volumes:
      - ${SAFEPICKING_EXPERIMENT:-../config/train.toml}:/config/experiment.toml:ro
      - piles:/data/.cache
    depends_on:
      replay:
        condition: service_healthy
      learner:
        condition: service_started
    healthcheck:
      test: ["CMD", "safepicking", "probe", "http://127.0.0.1:9104/ready"]
      interval: 5s
      timeout: 5s
      retries: 5
      start_period: 60s

  evaluator:
    <<: *safepicking
    command: [evaluator]
    environment:
      <<: *env
      SAFEPICKING_EVAL_METRICS_LISTEN: 0.0.0.0:9103
    volumes:
      - ${SAFEPICKING_EXPERIMENT:-../config/train.toml}:/config/experiment.toml:ro
      - run:/data/run
      - piles:/data/.cache
    depends_on:
      learner:
        condition: service_started
    healthcheck:
      test: ["CMD", "safepicking", "probe", "http://127.0.0.1:9103/ready"]
      interval: 5s
      timeout: 5s
      retries: 5
      start_period: 60s

  policy:
    <<: *safepicking
    command:
      - serve
      - --follow
      - http://learner:50070
      - --listen
      - 0.0.0.0:50061
      - --metrics-listen
      - 0.0.0.0:9102
    ports:
      - "127.0.0.1:${SAFEPICKING_POLICY_PORT:-50061}:50061"
    depends_on:
      learner:
        condition: service_started
    healthcheck:
      test: ["CMD", "safepicking", "probe", "http://127.0.0.1:9102/ready"]
      interval: 5s
      timeout: 5s
      retries: 5
      start_period: 120s

  prometheus:
    image: ${SAFEPICKING_PROMETHEUS_IMAGE:-safepicking-prometheus:latest}
    restart: unless-stopped
    init: true
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --web.listen-address=0.0.0.0:9090
      - --web.enable-lifecycle
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/rules.yml:/etc/prometheus/rules.yml:ro
      - prometheus:/prometheus
    ports:
      - "127.0.0.1:${SAFEPICKING_PROMETHEUS_PORT:-9090}:9090"
    healthcheck:
      test: ["CMD", "safepicking", "probe", "http://127.0.0.1:9090/-/ready"]
      interval: 5s
      timeout: 5s
      retries: 5

volumes:
  replay-checkpoints:
  run:
  piles:
  prometheus:
