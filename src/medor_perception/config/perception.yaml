# perception_node parameters: python -m medor_perception.perception_node --ros-args --params-file <this file>
#   -p category:=Shirt
# (installed as share/medor_perception/config/perception.yaml). Ranges and meanings: perception_node.py PARAMETERS.
perception_node:
  ros__parameters:
    method: medor                # medor (the model) | vcd (the visible point cloud as the mesh, no model)
    category: Shirt              # Trousers | Shirt | Dress | Skirt | Jumpsuit
    checkpoint: ""               # a model.pt; "" = checkpoints.<category>
    checkpoints:                 # the shipped cpu models (relative paths: in share/medor_perception);
      Shirt: models/perception_cpu_shirt.pt         # make perception-model CATEGORY=... trains one
      Trousers: models/perception_cpu_trousers.pt
      Dress: ""
      Skirt: ""
      Jumpsuit: ""
    device: cpu
    torch_threads: 1
    grid_resolution: 128         # paper
    finetune_iterations: 100     # reference code
    finetune_learning_rate: 0.001
    finetune_chamfer_weight: 1.0
    finetune_consistency_weight: 10.0
    finetune_table_weight: 10.0
    min_height: 0.002            # m above the table: cloth (one sim layer rests at 3.9 mm; a real camera: 4-5 mm)
    ransac_table: false
    image_qos: latched           # latched (sim_node) | sensor_data (a camera driver's stream)
