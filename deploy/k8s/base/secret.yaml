# The bearer token robots present to the orchestrator (and clients to the REST critic). Deliberately
# empty: the entrypoint refuses to start with an empty token file. Set it out of band, e.g.
#   kubectl -n robocritic create secret generic robocritic-token \
#     --from-literal=token="$(python -c 'import secrets; print(secrets.token_urlsafe(32))')" \
#     --dry-run=client -o yaml | kubectl apply -f -
# or with a secretGenerator (behavior: replace) in your own overlay.
apiVersion: v1
kind: Secret
metadata:
  name: robocritic-token
type: Opaque
stringData:
  token: ""
