# kubectl apply -k deploy/k8s   (set the image with `kustomize edit set image xstreamvggt=REGISTRY/xstreamvggt:TAG`)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - pvc.yaml
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - redis.yaml
images:
  - name: xstreamvggt
    newTag: 0.1.0
