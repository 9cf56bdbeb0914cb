# Prometheus for Armada: scrapes the gateways and the fleet service, evaluates the backstop
# alerts of rules.yml and sends them to Alertmanager. Used by docker-compose.yml (mounted
# at /etc/prometheus); hosts are compose service names. Check it with
#   promtool check config config/prometheus/prometheus.yml
#
# A site with more gateways lists each one under the `armada-gateway` job: the rules and
# dashboards find gateways by that job name and the fleet service by `armada-fleet`.
#
# Key prefixes: an arm is (key_prefix, arm) in the rules and in Alertmanager's
# inhibitions (rules.yml). A gateway or fleet service with a [zenoh] key_prefix puts it on
# its per-arm series itself (label `key_prefix`, docs/metrics.md): targets need no label.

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

  - job_name: armada-fleet
    static_configs:
      - targets: ["fleet:9109"]
