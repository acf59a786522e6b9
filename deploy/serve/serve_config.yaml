# Serve config for the compose Ray head (`serve deploy`): the same application KubeRay's serveConfigV2
# declares. Settings come from the mounted file plus ROBOCRITIC_* variables of the Ray head's environment.
proxy_location: HeadOnly
http_options:
  host: 0.0.0.0
  port: 8000
applications:
  - name: robocritic
    route_prefix: /
    import_path: services.app:app_builder
    args:
      config: /etc/robocritic/settings.yaml
