// What a minions run needs on Azure, in one resource group:
//   - a container registry for the function image (infra/image/Dockerfile)
//   - a user-assigned identity with AcrPull on it, which container groups and
//     jobs pull the image with (no registry passwords)
//   - optionally a VNet: a subnet delegated to ACI (private IPs for the
//     functions) and a subnet for the Container Apps environment
//   - optionally a Container Apps environment with a serverless GPU workload
//     profile (T4 or A100) for the GPU learner
// Deploy:  az deployment group create -g <group> -f infra/azure/main.bicep -p prefix=<name>
// The outputs are the values of the [backend.azure] table (infra/azure/README.md).

@description('Short lowercase name that prefixes every resource (3-12 letters and digits).')
@minLength(3)
@maxLength(12)
param prefix string

@description('Region of every resource; the run\'s backend.azure.region.')
param location string = resourceGroup().location

@description('Deploy a VNet with a subnet delegated to ACI (functions get private IPs only). Always deployed when gpuType is set: the GPU learner has TCP ingress, which needs a VNet-integrated environment.')
param deployVnet bool = false

@description('GPU of the Container Apps environment for the GPU learner; none: no environment.')
@allowed([
  'none'
  'T4'
  'A100'
])
param gpuType string = 'none'

@description('Tags on every resource.')
param tags object = {
  app: 'minions'
}

// TCP ingress (the GPU learner's) needs an environment with a custom VNet
// (https://learn.microsoft.com/en-us/azure/container-apps/ingress-overview#tcp)
var vnetEnabled = deployVnet || gpuType != 'none'
var registryName = '${prefix}${uniqueString(resourceGroup().id)}'
var acrPullRoleId = '7f951dda-4ed3-4680-a7ca-43fe172d538d'
var gpuProfileTypes = {
  T4: 'Consumption-GPU-NC8as-T4'
  A100: 'Consumption-GPU-NC24-A100'
}

// Premium: private networking, retention and trust policies are available to it.
resource registry 'Microsoft.ContainerRegistry/registries@2023-07-01' = {
  // checkov:skip=CKV_AZURE_139: ACI and Container Apps pull over the public endpoint (with the identity, anonymous pull off)
  // checkov:skip=CKV_AZURE_166: quarantine would hold every pushed image until a scanner marks it verified
  // checkov:skip=CKV_AZURE_233: zone redundancy exists only in regions with availability zones
  name: registryName
  location: location
  tags: tags
  sku: {
    name: 'Premium'
  }
  properties: {
    adminUserEnabled: false
    anonymousPullEnabled: false
    dataEndpointEnabled: true
    publicNetworkAccess: 'Enabled'
    zoneRedundancy: 'Disabled'
    policies: {
      quarantinePolicy: {
        status: 'disabled'
      }
      retentionPolicy: {
        days: 30
        status: 'enabled'
      }
      trustPolicy: {
        type: 'Notary'
        status: 'enabled'
      }
    }
  }
}

resource pullIdentity 'Microsoft.ManagedIdentity/userAssignedIdentities@2023-01-31' = {
  name: '${prefix}-pull'
  location: location
  tags: tags
}

resource acrPull 'Microsoft.Authorization/roleAssignments@2022-04-01' = {
  name: guid(registry.id, pullIdentity.id, acrPullRoleId)
  scope: registry
  properties: {
    principalId: pullIdentity.properties.principalId
    principalType: 'ServicePrincipal'
    roleDefinitionId: subscriptionResourceId('Microsoft.Authorization/roleDefinitions', acrPullRoleId)
  }
}

resource functionsNsg 'Microsoft.Network/networkSecurityGroups@2023-09-01' = if (vnetEnabled) {
  name: '${prefix}-functions'
  location: location
  tags: tags
  properties: {
    securityRules: [
      {
        name: 'grpc-from-vnet'
        properties: {
          priority: 100
          direction: 'Inbound'
          access: 'Allow'
          protocol: 'Tcp'
          sourceAddressPrefix: 'VirtualNetwork'
          sourcePortRange: '*'
          destinationAddressPrefix: '*'
          destinationPortRange: '50051'
        }
      }
    ]
  }
}

resource vnet 'Microsoft.Network/virtualNetworks@2023-09-01' = if (vnetEnabled) {
  name: '${prefix}-vnet'
  location: location
  tags: tags
  properties: {
    addressSpace: {
      addressPrefixes: [
        '10.40.0.0/16'
      ]
    }
    subnets: [
      {
        name: 'functions'
        properties: {
          addressPrefix: '10.40.0.0/20'
          networkSecurityGroup: {
            id: functionsNsg.id
          }
          delegations: [
            {
              name: 'aci'
              properties: {
                serviceName: 'Microsoft.ContainerInstance/containerGroups'
              }
            }
          ]
        }
      }
      {
        name: 'containerapps'
        properties: {
          addressPrefix: '10.40.16.0/23'
          networkSecurityGroup: {
            id: functionsNsg.id
          }
          delegations: [
            {
              name: 'aca'
              properties: {
                serviceName: 'Microsoft.App/environments'
              }
            }
          ]
        }
      }
    ]
  }
}

resource logs 'Microsoft.OperationalInsights/workspaces@2023-09-01' = if (gpuType != 'none') {
  name: '${prefix}-logs'
  location: location
  tags: tags
  properties: {
    sku: {
      name: 'PerGB2018'
    }
    retentionInDays: 30
  }
}

resource environment 'Microsoft.App/managedEnvironments@2024-03-01' = if (gpuType != 'none') {
  name: '${prefix}-env'
  location: location
  tags: tags
  properties: {
    appLogsConfiguration: {
      destination: 'log-analytics'
      logAnalyticsConfiguration: {
        customerId: logs.properties.customerId
        sharedKey: logs.listKeys().primarySharedKey
      }
    }
    vnetConfiguration: vnetEnabled ? {
      infrastructureSubnetId: vnet.properties.subnets[1].id
      internal: true
    } : null
    workloadProfiles: [
      {
        name: 'Consumption'
        workloadProfileType: 'Consumption'
      }
      {
        name: 'gpu'
        workloadProfileType: gpuType == 'none' ? 'Consumption' : gpuProfileTypes[gpuType]
      }
    ]
  }
}

@description('backend.azure.registry_server, and the image is <this>/minions:<tag>.')
output registryServer string = registry.properties.loginServer

@description('backend.azure.registry_identity')
output registryIdentity string = pullIdentity.id

@description('backend.azure.subnet_id (empty without the VNet)')
output subnetId string = vnetEnabled ? vnet.properties.subnets[0].id : ''

@description('backend.azure.containerapps_environment_id (empty without a GPU type)')
output containerAppsEnvironmentId string = gpuType != 'none' ? environment.id : ''
