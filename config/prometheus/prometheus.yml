# Prometheus for Armada: scrapes the gateways and the fleet service, evaluates the backstop
# alerts of rules.yml and sends them to Alertmanager. Used by docker-compose.yml (mounted
# at /etc/prometheus); hosts are compose service names. Check it with
#   promtool check config config/prometheus/prometheus.yml
#
# A site with more gateways lists each one under the `armada-gateway` job: the rules and
# dashboards find gateways by that job name and the fleet service by `armada-fleet`.
#
# Key prefixes: a gateway with a [zenoh] key_prefix gets it as the `key_prefix` label of
# its target (`labels: {key_prefix: hall-a}` beside `targets`), one static_config per
# prefix. An arm is (key_prefix, arm) in the rules and in Alertmanager's inhibitions
# (rules.yml), and the fleet service exports the label itself on its per-arm series, so
# a gateway target without its prefix is an arm the fleet service does not see
# (ArmadaFleetDegraded, problem arms_not_seen). The `armada-fleet` target needs none: the
# service exports it from its own [zenoh] key_prefix.

global:
  # The gateway serves the latest value at scrape time (docs/metrics.md); 15 s is a sample
  # of each arm's 200 Hz signals, not an average. A scrape of 100 arms costs about 50 ms.
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s

rule_files:
  - rules.yml

alerting:
  alertmanagers:
    - static_configs:
        - targets: ["alertmanager:9093"]

scrape_configs:
  - job_name: armada-gateway
    static_configs:
      - targets: ["gateway:9108"]
      # - targets: ["gw-hall-b:9108"]
      #   labels: {key_prefix: hall-b}

  - job_name: armada-fleet
    static_configs:
      - targets: ["fleet:9109"]
