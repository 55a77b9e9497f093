# Prometheus for docker-compose.yml (profile "monitoring"): scrapes every grasp replica's own /metrics.
#
# Docker's DNS answers "grasp" with one address per replica, so DNS service discovery finds each of them
# (and the ones added by scaling, within refresh_interval). Scraping through nginx would sample one
# replica at random per scrape: never do that. On Kubernetes use kubernetes_sd_configs (role: pod).
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: grasp
    metrics_path: /metrics
    dns_sd_configs:
      - names: ["grasp"]
        type: A
        port: 8000
        refresh_interval: 15s
    # With GRASP_API_KEY set, /metrics asks for the key too: mount a file holding it and uncomment.
    # authorization:
    #   type: Bearer
    #   credentials_file: /etc/prometheus/grasp-api-key
