# Prometheus scrape configuration for a VeriSpace deployment.
# prometheus --config.file=deploy/prometheus.yml
global:
  scrape_interval: 5s

scrape_configs:
  - job_name: verispace-coordinator
    static_configs:
      - targets: ["127.0.0.1:9100"]
  - job_name: verispace-sampler
    static_configs:
      - targets: ["127.0.0.1:9101"]
  - job_name: verispace-verifier
    # One target per replica: deploy/launch.sh gives replica i the port 9102 + i.
    static_configs:
      - targets: ["127.0.0.1:9102", "127.0.0.1:9103", "127.0.0.1:9104", "127.0.0.1:9105"]
