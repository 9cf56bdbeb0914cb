# Backstop alerts for Armada, evaluated by Prometheus from the gateways' and the fleet
# service's own metrics (docs/metrics.md, docs/fleet.md "Metrics").
#
# The fleet service raises every alarm and pages through Alertmanager itself. These rules
# cover what it cannot report: a gateway that is down (its arms' fleet alerts are then
# inhibited by ArmadaGatewayDown, see config/alertmanager/alertmanager.yml), and the fleet
# service itself down or unable to page. While the fleet service is not paging for every
# streaming arm (`armada_fleet:paging` below has no value), the per-arm backstops (telemetry
# stale, errors active, joint hot) fire from the gateways' metrics instead, so an arm's
# faults page even with the fleet service down; while it pages they stay silent, so one
# fault pages once.
#
# Labels: `arm` on every per-arm alert (Alertmanager groups and inhibits by it) and
# `severity` (`critical` or `warning`, routed as the fleet service's alerts are).
# Jobs: `armada-gateway` for the gateways, `armada-fleet` for the fleet service
# (config/prometheus/prometheus.yml). Checked by `promtool check rules` and exercised by
# `promtool test rules config/prometheus/rules_test.yml`.

groups:
  - name: armada-backstop
    rules:
      # 1 while every fleet service is up, reaches Alertmanager, and sees at least as many
      # arms online as the gateways stream; no value otherwise. The per-arm backstops
      # below fire only while it has no value.
      - record: armada_fleet:paging
        expr: >-
          min(armada_fleet_up{job="armada-fleet"}) == 1
          and on () min(armada_fleet_alertmanager_up{job="armada-fleet"}) == 1
          and on () sum(armada_fleet_arms_online{job="armada-fleet"})
          >= (count(armada_arm_up{job="armada-gateway"} == 1) or vector(0))

      # One alert per arm of a gateway Prometheus cannot scrape (the arms it served in the
      # last 6 h), so that Alertmanager inhibits that arm's fleet alerts; a gateway with no
      # arm known in that window gets one alert without `arm`.
      - alert: ArmadaGatewayDown
        expr: >-
          (
            max by (job, instance, arm) (last_over_time(armada_arm_info{job="armada-gateway"}[6h]))
            unless on (instance) (up{job="armada-gateway"} == 1)
          )
          or on (instance)
          (up{job="armada-gateway"} == 0)
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: >-
            gateway {{ $labels.instance }} is down{{ with $labels.arm }}: arm {{ . }} is not
            watched{{ end }}
          description: >-
            Prometheus cannot scrape the gateway at {{ $labels.instance }}. Its arms'
            telemetry, metrics and fleet alarms stop; the fleet service's alerts for them
            are inhibited while this alert fires.

      - alert: ArmadaFleetDown
        expr: >-
          up{job="armada-fleet"} == 0
          or armada_fleet_up{job="armada-fleet"} == 0
          or absent(up{job="armada-fleet"})
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "fleet service{{ with $labels.instance }} {{ . }}{{ end }} is down"
          description: >-
            The fleet service raises no alarms and sends no alerts. Its alerts already in
            Alertmanager expire within 3 x its resend_interval; Prometheus' per-arm
            backstops (ArmadaArmTelemetryStale, ArmadaArmErrorsActive, ArmadaJointHot)
            fire instead.

      - alert: ArmadaFleetDegraded
        expr: >-
          armada_fleet_up{job="armada-fleet"} == 1
          and armada_fleet_alertmanager_up{job="armada-fleet"} == 0
        for: 2m
        labels:
          severity: warning
          problem: alertmanager_unreachable
        annotations:
          summary: "fleet service {{ $labels.instance }} cannot reach Alertmanager"
          description: >-
            Its alarms are not paged; Prometheus' per-arm backstops fire instead. See
            armada_fleet_alertmanager_failed_total and the service's log.

      - alert: ArmadaFleetDegraded
        expr: >-
          armada_fleet_up{job="armada-fleet"} == 1
          and armada_fleet_journal_up{job="armada-fleet"} == 0
        for: 2m
        labels:
          severity: warning
          problem: journal_down
        annotations:
          summary: "fleet service {{ $labels.instance }} cannot write its journal"
          description: >-
            Alarm transitions are still published and paged, but not recorded: they are
            lost for `armada alarms` and after a restart.

      - alert: ArmadaFleetDegraded
        expr: >-
          sum(armada_fleet_arms_online{job="armada-fleet"})
          < count(armada_arm_up{job="armada-gateway"} == 1)
        for: 2m
        labels:
          severity: warning
          problem: arms_not_seen
        annotations:
          summary: >-
            the fleet service sees {{ $value }} arms online, fewer than the gateways stream
          description: >-
            The fleet service does not receive some arms' streams (Zenoh routing, or a
            [zenoh] key_prefix that differs from the gateway's). Prometheus' per-arm
            backstops fire for all arms meanwhile.

      - alert: ArmadaArmTelemetryStale
        expr: >-
          armada_arm_up{job="armada-gateway"} == 0
          unless on () armada_fleet:paging
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "arm {{ $labels.arm }}: no telemetry (gateway {{ $labels.instance }})"
          description: >-
            The gateway receives no datagrams from the arm. Its push state
            (armada_push_state) tells why: down (no TCP link), stale (configured, nothing
            arrives), conflict (another tool keeps taking the push).

      - alert: ArmadaArmErrorsActive
        expr: >-
          armada_arm_error_active{job="armada-gateway"} == 1
          unless on () armada_fleet:paging
        for: 15s
        labels:
          severity: critical
        annotations:
          summary: >-
            arm {{ $labels.arm }}{{ with $labels.joint }} joint {{ . }}{{ end }}
            {{ $labels.code }}: {{ $labels.text }}
          description: >-
            Active {{ $labels.source }} fault {{ $labels.code }} ({{ $labels.text }}),
            reported by the controller.

      # The fleet service's default thresholds ([rules] overtemp_warn_c = 60,
      # overtemp_crit_c = 70); a site that changes those changes these two.
      - alert: ArmadaJointHot
        expr: >-
          armada_joint_temperature_celsius{job="armada-gateway"} >= 70
          unless on () armada_fleet:paging
        for: 30s
        keep_firing_for: 1m
        labels:
          severity: critical
        annotations:
          summary: >-
            arm {{ $labels.arm }} joint {{ $labels.joint }} at {{ printf "%.1f" $value }} °C
            (critical at 70 °C)
          description: "The joint is at or above 70 °C; the controller may stop the arm."

      - alert: ArmadaJointHot
        expr: >-
          armada_joint_temperature_celsius{job="armada-gateway"} >= 60 < 70
          unless on () armada_fleet:paging
        for: 30s
        keep_firing_for: 1m
        labels:
          severity: warning
        annotations:
          summary: >-
            arm {{ $labels.arm }} joint {{ $labels.joint }} at {{ printf "%.1f" $value }} °C
            (warning at 60 °C)
          description: "The joint is at or above 60 °C and below the critical 70 °C."
