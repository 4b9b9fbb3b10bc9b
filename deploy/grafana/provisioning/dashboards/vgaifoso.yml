# Loads the dashboards in deploy/grafana/dashboards/ (mounted read-only at the path below by
# docker-compose.yml). They are generated: edit deploy/grafana/build_dashboards.py, not the JSON,
# and not the UI (allowUiUpdates is off so a change there cannot silently diverge from the files).
apiVersion: 1

providers:
  - name: vgaifoso
    orgId: 1
    folder: VGAIfO-SO
    folderUid: vgaifoso
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /etc/grafana/dashboards/vgaifoso
      foldersFromFilesStructure: false
