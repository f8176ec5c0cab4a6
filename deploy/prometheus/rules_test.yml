# promtool test rules deploy/prometheus/rules_test.yml
rule_files:
  - rules.yml
evaluation_interval: 15s
tests:
  # The learner stops while actors keep inserting: stalled fires, starving
  # and no-inserts do not.
  - interval: 15s
    input_series:
      - series: 'safepicking_learner_iterations_total{job="learner"}'
        values: '0+10x8 80x40'
      - series: 'safepicking_replay_inserts_total{job="replay"}'
        values: '0+100x48'
      - series: 'safepicking_replay_sample_wait_seconds_total{job="replay"}'
        values: '0+1x48'
      - series: 'up{job="learner"}'
        values: '1x48'
    alert_rule_test:
      - eval_time: 10m
        alertname: SafePickingLearnerStalled
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: "The learner has made no update in 2 minutes while actors insert"
      - eval_time: 10m
        alertname: SafePickingReplayNoInserts
        exp_alerts: []
      - eval_time: 10m
        alertname: SafePickingReplayStarving
        exp_alerts: []
      - eval_time: 1m
        alertname: SafePickingLearnerStalled
        exp_alerts: []
    promql_expr_test:
      - expr: safepicking:replay_inserts:rate1m
        eval_time: 5m
        exp_samples:
          - labels: 'safepicking:replay_inserts:rate1m'
            value: 6.666666666666667
  # The learner waits on the limiter nearly all the time (actors too slow):
  # starving fires; the learner still moves, so stalled does not.
  - interval: 15s
    input_series:
      - series: 'safepicking_learner_iterations_total{job="learner"}'
        values: '0+1x48'
      - series: 'safepicking_replay_inserts_total{job="replay"}'
        values: '0+2x48'
      - series: 'safepicking_replay_sample_wait_seconds_total{job="replay"}'
        values: '0+14x48'
    alert_rule_test:
      - eval_time: 10m
        alertname: SafePickingReplayStarving
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "The learner waits for transitions 93.33% of the time"
      - eval_time: 10m
        alertname: SafePickingLearnerStalled
        exp_alerts: []
  # Actors gone: nothing is inserted.
  - interval: 15s
    input_series:
      - series: 'safepicking_replay_inserts_total{job="replay"}'
        values: '500x48'
    alert_rule_test:
      - eval_time: 6m
        alertname: SafePickingReplayNoInserts
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: "No transition reached the replay service in 2 minutes"
