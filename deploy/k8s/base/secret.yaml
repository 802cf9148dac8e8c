# The bearer token every RPC needs. Replace it (the example overlay makes
# one with a secretGenerator); never commit a real one.
apiVersion: v1
kind: Secret
metadata:
  name: mqmt-token
type: Opaque
stringData:
  token: change-me-before-deploying
