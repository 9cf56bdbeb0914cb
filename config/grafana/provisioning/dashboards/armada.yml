# Grafana provisioning: the Armada dashboards, read from the directory docker-compose.yml
# mounts config/grafana/dashboards at. Edits made in Grafana's UI are not saved back
# (change the JSON files instead).
apiVersion: 1

providers:
  - name: armada
    folder: Armada
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
