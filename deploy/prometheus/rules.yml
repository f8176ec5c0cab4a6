# Recording and alerting rules for a SafePicking fleet (promtool check rules;
# rules_test.yml holds their unit tests: promtool test rules).
groups:
  - name: safepicking.recording
    rules:
      - record: safepicking:env_steps:rate1m
        expr: sum(rate(safepicking_actor_env_steps_total[1m]))
      - record: safepicking:learner_updates:rate1m
        expr: sum(rate(safepicking_learner_iterations_total[1m]))
      - record: safepicking:replay_inserts:rate1m
        expr: sum(rate(safepicking_replay_inserts_total[1m]))
      - record: safepicking:replay_sample_wait:ratio1m
        # Seconds per second the learner's sample calls waited on the rate
        # limiter (1 = always waiting for actors).
        expr: sum(rate(safepicking_replay_sample_wait_seconds_total[1m]))
      - record: safepicking:actor_policy_lag:max
        expr: max(safepicking_actor_policy_lag_versions)

  - name: safepicking.alerts
    rules:
      - alert: SafePickingLearnerDown
        expr: up{job="learner"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "The learner's metrics endpoint is not answering"
      - alert: SafePickingLearnerStalled
        # Actors are producing transitions but the learner's iteration does
        # not move.
        expr: |
          sum(rate(safepicking_learner_iterations_total[2m])) == 0
          and on() sum(rate(safepicking_replay_inserts_total[2m])) > 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "The learner has made no update in 2 minutes while actors insert"
      - alert: SafePickingReplayStarving
        # The learner waits on the rate limiter most of the time: too few
        # actors (or actors that stopped) for replay ratio 16.
        expr: sum(rate(safepicking_replay_sample_wait_seconds_total[2m])) > 0.8
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "The learner waits for transitions {{ $value | humanizePercentage }} of the time"
      - alert: SafePickingReplayNoInserts
        expr: sum(rate(safepicking_replay_inserts_total[2m])) == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "No transition reached the replay service in 2 minutes"
      - alert: SafePickingPolicyLagHigh
        expr: max(safepicking_actor_policy_lag_versions) > 500
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "An actor acts with parameters {{ $value }} versions old"
