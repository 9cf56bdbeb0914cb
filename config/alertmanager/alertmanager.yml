# Alertmanager configuration for Armada's fleet service (Alertmanager 0.25+, Debian's
# prometheus-alertmanager). Check it with:
#   amtool check-config config/alertmanager/alertmanager.yml
#
# Alerts come from two senders:
#   - the fleet service (POST /api/v2/alerts): alertname Armada<Kind> (ArmadaArmError,
#     ArmadaJointError, ArmadaJointOvertemp, ArmadaJointOvertempPredicted,
#     ArmadaEmergencyStop, ArmadaArmOffline, ArmadaPushConflict, ArmadaControllerLinkDown)
#     with labels arm, kind, severity, fleet, alarm_id, key_prefix (its [zenoh]
#     key_prefix, when not empty), code/joint where they apply, and
#     held_while_offline="true" on every alert except ArmadaArmOffline;
#   - Prometheus, as a backstop when a gateway itself is down: ArmadaGatewayDown with an
#     `arm` label per arm of that gateway, and its `key_prefix` label when the gateway
#     has a [zenoh] key_prefix (from the gateway's last armada_arm_info; see
#     docs/fleet.md, "Alertmanager").
#
# An arm is (key_prefix, arm): arm ids repeat across sites with different key prefixes
# (docs/scale-out.md), so the inhibitions match on both (a label absent on both sides,
# a site without a prefix, is equal).
#
# A site changes the receiver below (the placeholder posts to a webhook on this host):
# replace the webhook URL, or add email_configs / slack_configs / pagerduty_configs to
# the `armada-oncall` receiver, then `amtool check-config` and reload Alertmanager
# (`systemctl reload prometheus-alertmanager`, or POST /-/reload).

global:
  # Only for alerts sent without endsAt; the fleet service always sets endsAt (3 x its
  # resend_interval ahead while firing), so its alerts resolve by themselves if it dies.
  resolve_timeout: 5m

route:
  receiver: armada-oncall
  # One notification per arm (key_prefix and arm: see above) and alert name: a collision
  # that raises five joint errors on one arm pages once, listing the five.
  group_by: [key_prefix, arm, alertname]
  # Wait for the rest of a burst (one fault often raises several codes at once).
  group_wait: 10s
  # New alerts in a group already notified go out after this long.
  group_interval: 1m
  # Remind while an alert stays active: about twice per shift.
  repeat_interval: 4h
  routes:
    - matchers: ['severity="critical"']
      receiver: armada-oncall
      group_wait: 5s
      repeat_interval: 1h
    - matchers: ['severity="warning"']
      receiver: armada-oncall
      group_wait: 30s
      repeat_interval: 4h

receivers:
  - name: armada-oncall
    webhook_configs:
      # Placeholder: a webhook on this host. Point it at the site's paging bridge.
      - url: http://127.0.0.1:9095/armada/alerts
        send_resolved: true

# Keep inhibit_rules the last top-level key: testbed/alertmanager.py runs these
# rules verbatim with its own route and receiver.
inhibit_rules:
  # While an arm is offline, its other alerts are held: Alertmanager does not notify them.
  # Only the fleet service that sees it offline holds them, hence `fleet` too.
  - source_matchers: ['alertname="ArmadaArmOffline"']
    target_matchers: ['held_while_offline="true"']
    equal: [fleet, key_prefix, arm]
  # While the arm's gateway is down (Prometheus backstop), every fleet alert of that arm,
  # its offline alert included, is a consequence.
  - source_matchers: ['alertname="ArmadaGatewayDown"']
    target_matchers: ['fleet=~".+"']
    equal: [key_prefix, arm]
