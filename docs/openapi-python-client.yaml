# Configuration for openapi-python-client (tests/test_service_client.py generates a client
# from docs/openapi.json with it): the generator knows JSON, text and octet-stream bodies
# only, so every binary media type the API declares is read as bytes (a File).
content_type_overrides:
  image/png: application/octet-stream
  image/x-exr: application/octet-stream
  image/vnd.radiance: application/octet-stream
  image/jpeg: application/octet-stream
  image/tiff: application/octet-stream
  application/x-ies-lm-63: application/octet-stream
  application/x-eulumdat: application/octet-stream
  application/x-npy: application/octet-stream
  application/x-npz: application/octet-stream
  model/x-ply: application/octet-stream
  model/obj: application/octet-stream
  model/mtl: application/octet-stream
  model/gltf-binary: application/octet-stream
  model/stl: application/octet-stream
  model/vnd.usda: application/octet-stream
  text/x-python: application/octet-stream
  multipart/byteranges: application/octet-stream
