# A small ESPresense-companion config.yaml for tests (written for blepos; not a real house).
# Ground floor 10 m x 8 m with three rooms; one node upstairs and one moving node,
# both of which the importer must skip for the ground floor.
mqtt:
  host: mosquitto
  port: 1883
timeout: 30
floors:
  - id: ground
    name: Ground Floor
    bounds: [[0, 0, 0], [10, 8, 2.7]]
    rooms:
      - name: Kitchen
        points: [[0, 0], [4, 0], [4, 4], [0, 4]]
      - name: Hall
        points: [[0, 4], [4, 4], [4, 8], [0, 8], [0, 4]]
      - name: Living Room
        points: [[4, 0], [10, 0], [10, 8], [4, 8]]
  - name: Upstairs
    bounds: [[0, 0, 2.7], [10, 8, 5.4]]
    rooms:
      - name: Bedroom
        points: [[0, 0], [10, 0], [10, 8], [0, 8]]
nodes:
  - name: Kitchen
    point: [1.0, 1.0, 1.2]
    floors: ["ground"]
  - name: Living Room
    point: [9.0, 1.0, 1.5]
    floors: ["ground"]
  - name: Hall
    point: [1.0, 7.0, 2.0]
    floors: ["ground", "upstairs"]
  - id: porch
    name: Front Porch
    point: [9.5, 7.5, 0.5]
    floors: ["ground"]
  - name: Bedroom
    point: [5.0, 5.0, 3.9]
    floors: ["upstairs"]
  - name: Car
    stationary: false
    point: [12.0, 4.0, 0.5]
    floors: ["ground"]
devices:
  - id: "watch:*"
  - id: "phone:*"
